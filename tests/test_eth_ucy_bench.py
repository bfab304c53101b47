"""bench/eth_ucy.py: the protocol's window counting, causality of the inputs, the
pedestrian labeller, and the --quick path on a tiny subset of the real files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import load_bench

ROOT = Path(__file__).resolve().parents[1]
ETH = ROOT.parent / "shared" / "data" / "real" / "eth_ucy"
needs_real = pytest.mark.skipif(not ETH.is_dir(), reason=f"ETH/UCY samples absent ({ETH}; "
                                "they sit beside the project in ../shared/data/real)")


def _bench():
    return load_bench("eth_ucy")


def brute_force_pairs(path: Path, need: int = 20) -> set[tuple[int, int]]:
    """(start frame, pedestrian) for every pedestrian present in ``need`` consecutive
    annotated frames (spaced by the file's frame step), from the text directly."""
    at: dict[int, set[int]] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            f, p, _, _ = line.split()
            at.setdefault(int(float(f)), set()).add(int(float(p)))
    frames = sorted(at)
    step = 0
    for a, b in zip(frames, frames[1:]):
        step = math.gcd(step, b - a)
    out = set()
    for start in frames:
        for p in at[start]:
            if all(p in at.get(start + k * step, ()) for k in range(need)):
                out.add((start, p))
    return out


@needs_real
@pytest.mark.parametrize("rel", ["eth/test/biwi_eth.txt", "zara1/test/crowds_zara01.txt"])
def test_window_counting_matches_brute_force(rel):
    b = _bench()
    path = ETH / rel
    want = brute_force_pairs(path)
    assert b.count_agent_windows(path) == len(want)
    windows, counts = b.read_windows(path)
    assert counts["files"] == 1 and counts["windows"] == len(windows)
    got = set()
    for s in b.per_agent(windows):
        start = int(s.scenario_id.split("@")[1].split("#")[0])
        assert s.valid[s.focal].all() and s.n_past == 8 and s.n_future == 12
        got.add((start, int(s.track_ids[s.focal])))
    assert got == want
    assert len({start for start, _ in want}) == len(windows)  # windows with >= 1 pedestrian


@needs_real
def test_inputs_never_read_the_future(tmp_path):
    """Changing a pedestrian's future (in the text file) changes nothing the model reads:
    past positions, headings, velocities, and the predictions themselves."""
    import torch

    from nlcap.data import collate
    from nlcap.model import NlcapConfig, NlcapModel
    from nlcap.vocab.base import SyntheticVocabulary

    b = _bench()
    src = ETH / "zara1" / "test" / "crowds_zara01.txt"
    lines = src.read_text().splitlines()[:1500]
    a_file = tmp_path / "a.txt"
    a_file.write_text("\n".join(lines) + "\n")
    windows, _ = b.read_windows(a_file)
    scenes = list(b.per_agent(windows))[:40]
    # move every row after each window's t = 0 by a large offset in a second copy
    s0 = scenes[0]
    t0_frame = int(s0.scenario_id.split("@")[1].split("#")[0]) + 7 * 10
    moved = []
    for ln in lines:
        f, p, x, y = ln.split()
        if int(float(f)) > t0_frame:
            x, y = str(float(x) + 7.0), str(float(y) - 5.0)
        moved.append("\t".join([f, p, x, y]))
    b_file = tmp_path / "b.txt"
    b_file.write_text("\n".join(moved) + "\n")
    w2, _ = b.read_windows(b_file)
    by_id = {s.scenario_id.split("@")[1]: s for s in b.per_agent(w2)}
    first = [s for s in scenes if s.scenario_id.split("@")[1] == s0.scenario_id.split("@")[1]]
    assert first
    twins = [by_id[s.scenario_id.split("@")[1]] for s in first]
    for s, t in zip(first, twins):
        p = s.n_past
        assert np.array_equal(s.positions[:, :p], t.positions[:, :p])
        assert np.array_equal(s.heading[:, :p], t.heading[:, :p])
        assert np.array_equal(s.velocity[:, :p], t.velocity[:, :p])
        assert not np.array_equal(s.positions[:, p:], t.positions[:, p:])  # futures differ
    vocab = SyntheticVocabulary()
    for variant in ("lstm", "ours"):
        torch.manual_seed(0)
        model = NlcapModel(NlcapConfig.for_vocabulary(vocab, variant=variant, past_steps=8,
                                                      future_steps=12), vocab=vocab).eval()
        outs = []
        for group in (first, twins):
            batch = collate(group, model.config.batch_config())
            g = torch.Generator().manual_seed(3)
            with torch.no_grad():  # the raw batch, futures included: the model must ignore them
                outs.append(model(batch, 5, generator=g).trajectories)
        assert torch.equal(outs[0], outs[1]), variant


@needs_real
def test_pedestrian_labeller_words(tmp_path):
    from nlcap.annotation.synthetic import annotate

    b = _bench()
    lines = (ETH / "zara1" / "test" / "crowds_zara01.txt").read_text().splitlines()[:2500]
    f = tmp_path / "z.txt"
    f.write_text("\n".join(lines) + "\n")
    windows, _ = b.read_windows(f)
    scenes = list(b.per_agent(windows))
    ann = annotate(scenes, b.pedestrian_labeller())
    words = [w for s, d in zip(scenes, ann.descriptions) for w in d[s.focal]]
    assert {"LaneKeep", "LaneChangeLeft", "LaneChangeRight"}.isdisjoint(words)
    assert {"MoveSlow", "Stop"} <= set(words)
    described = sum(bool(d[s.focal]) for s, d in zip(scenes, ann.descriptions))
    assert described == len(scenes)  # standing people are described too (Stop)


def _tiny_copy(dst: Path, split: str = "zara1", lines: int = 1200) -> Path:
    """The first ``lines`` rows of each file of one split (a subset in tmp, never in the repo)."""
    for part in ("train", "val", "test"):
        files = sorted((ETH / split / part).glob("*.txt"))[:2]
        (dst / split / part).mkdir(parents=True)
        for f in files:
            rows = f.read_text().splitlines()[:lines]
            (dst / split / part / f.name).write_text("\n".join(rows) + "\n")
    return dst


@needs_real
def test_quick_path_on_a_tiny_subset(tmp_path, capsys):
    b = _bench()
    data = _tiny_copy(tmp_path / "eth_ucy")
    argv = ["--quick", "--json", "--splits", "zara1", "--data", str(data), "--work",
            str(tmp_path / "work"), "--train-scenes", "48", "--val-scenes", "16",
            "--test-agents", "24", "--epochs", "1", "--out", str(tmp_path / "r.json")]
    assert b.main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert json.loads((tmp_path / "r.json").read_text())["rows"] == doc["rows"]
    assert doc["setting"] == "quick" and "K=20" in doc["protocol"]
    assert [r["model"] for r in doc["rows"]] == ["constant_velocity", "lstm", "mha", "ours"]
    for r in doc["rows"]:
        z = r["splits"]["zara1"]
        assert z["agents"] == 24 and z["k"] == (1 if r["model"] == "constant_velocity" else 20)
        assert 0 < z["minADE"] < z["minFDE"] < 10
        assert "avg" not in r  # one split: no five-split average
    assert doc["data"]["zara1"]["train"]["used"] == 48
    assert {p["model"] for p in doc["published"]} >= {"Social-GAN", "LED"}

    # the constant-velocity row, recomputed here from the test scenes' world positions
    from nlcap.data import load_scenes

    prepared = next((tmp_path / "work" / "data").glob("zara1-*"))
    test = load_scenes(prepared / "test")
    ade, fde = [], []
    for s in test:
        p = s.positions[s.focal].astype(np.float64)
        v = p[7] - p[6]
        pred = p[7] + v * np.arange(1, 13)[:, None]
        err = np.linalg.norm(pred - p[8:], axis=-1)
        ade.append(err.mean())
        fde.append(err[-1])
    cv = doc["rows"][0]["splits"]["zara1"]
    assert cv["minADE"] == pytest.approx(np.mean(ade), abs=1e-4)
    assert cv["minFDE"] == pytest.approx(np.mean(fde), abs=1e-4)
    # the table names the setting and the protocol
    table = b.format_table(doc)
    assert "quick" in table and "NOT comparable" in table and "Social-GAN" in table


def test_settings_are_checked(tmp_path):
    b = _bench()
    with pytest.raises(ValueError, match="unknown splits"):
        b.Settings(data=str(tmp_path), splits=("nowhere",)).validate()
    with pytest.raises(ValueError, match="missing"):
        b.Settings(data=str(tmp_path), splits=("eth",)).validate()
    assert b.main(["--data", str(tmp_path / "absent"), "--splits", "eth"]) == 1
