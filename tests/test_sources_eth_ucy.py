"""ETH/UCY reader: file counts, window counting (checked by brute force), bad rows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nlcap.sources import get_reader
from nlcap.sources.common import BadInput, Window
from nlcap.sources.eth_ucy import count_windows, file_log

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
ETH = REAL / "eth_ucy"
needs_real = pytest.mark.skipif(not ETH.is_dir(), reason=f"real samples absent ({ETH})")
reader = get_reader("eth_ucy")

# frames and pedestrians of the test files (the leave-one-out scenes)
COUNTS = {
    "eth/test/biwi_eth.txt": (876, 360),
    "hotel/test/biwi_hotel.txt": (1168, 389),
    "univ/test/students001.txt": (444, 415),
    "univ/test/students003.txt": (541, 434),
    "zara1/test/crowds_zara01.txt": (872, 148),
    "zara2/test/crowds_zara02.txt": (1052, 204),
}


def _write(path: Path, rows) -> Path:
    path.write_text("".join(f"{f}\t{p}\t{x}\t{y}\n" for f, p, x, y in rows))
    return path


def brute_force_windows(path: Path, need: int = 20, min_complete: int = 1):
    """Independent count: for each start frame, pedestrians present in all ``need`` frames
    spaced by the frame step, on frame numbers directly (no arrays)."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    at: dict[int, set[int]] = {}
    for f, p, _, _ in rows:
        at.setdefault(int(float(f)), set()).add(int(float(p)))
    frames = sorted(at)
    step = int(np.gcd.reduce(np.diff(frames)))
    out = []
    for start in range(frames[0], frames[-1] - (need - 1) * step + 1, step):
        common = None
        for k in range(need):
            s = at.get(start + k * step, set())
            common = s if common is None else common & s
            if not common:
                break
        if common and len(common) >= min_complete:
            out.append((start, sorted(common)))
    return out


def test_windows_and_focal_candidates(tmp_path):
    rows = [(10 * k, 1, 0.4 * k, 0.0) for k in range(30)]            # complete everywhere
    rows += [(10 * k, 2, 1.0, 0.1 * k) for k in range(5, 27)]        # complete for 3 starts
    rows += [(10 * k, 3, -1.0, 0.0) for k in range(0, 30, 2)]        # never complete
    f = _write(tmp_path / "toy.txt", rows)
    scenes = list(reader.scenes(f))
    assert len(scenes) == 30 - 20 + 1
    assert [s.scenario_id for s in scenes[:2]] == ["toy@0", "toy@10"]
    s = scenes[5]  # frames 50..240: pedestrians 1 and 2 complete, 3 context
    assert s.track_ids == ("1", "2", "3") and s.meta["focal_candidates"] == [0, 1]
    assert (s.n_past, s.n_future, s.dt) == (8, 12, 0.4)
    assert s.valid[2].sum() == 10 and s.agent_types == ("pedestrian",) * 3
    np.testing.assert_allclose(s.velocity[0, 1:], np.tile([1.0, 0.0], (19, 1)), rtol=1e-5)
    assert len(list(reader.scenes(f, min_complete=2))) == 3
    bf = brute_force_windows(f)
    assert [(int(s.scenario_id.split("@")[1]), sorted(int(s.track_ids[i]) for i in
             s.meta["focal_candidates"])) for s in scenes] == bf
    assert len(list(reader.scenes(f, Window(stride=5)))) == 3


def test_time_gap_is_not_glued(tmp_path):
    """Frames 0..90 and 200..390: no 20-step window spans the gap."""
    rows = [(10 * k, 1, float(k), 0.0) for k in list(range(10)) + list(range(20, 40))]
    f = _write(tmp_path / "gap.txt", rows)
    scenes = list(reader.scenes(f))
    assert [s.scenario_id for s in scenes] == ["gap@200"]
    (r,) = list(reader.results(f))
    assert len(r.window_skips) == (40 - 20 + 1) - 1


@pytest.mark.parametrize("text, match", [
    ("0 1 1.0 2.0\n10 1 nan 2.0\n", r"line 2: NaN or infinite"),
    ("0 1 1.0 2.0\n10 1 1.0\n", r"line 2: expected 4 columns"),
    ("0 1 1.0 2.0\n\n10 1 1.0 abc\n", r"line 3: not a number"),
    ("0 1 1.0 2.0\n10 1 inf 2.0\n", r"line 2: NaN or infinite"),
    ("0 1 1.0 2.0\n0 1 1.5 2.0\n", r"second row for pedestrian 1 in frame 0"),
    ("", r"empty file"),
])
def test_bad_rows(tmp_path, text, match):
    f = tmp_path / "bad.txt"
    f.write_text(text)
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(f))
    assert str(e.value).startswith(str(f))


@needs_real
def test_real_file_counts():
    for rel, (frames, peds) in COUNTS.items():
        log = file_log(ETH / rel, {})
        assert (log.meta["file_frames"], log.meta["file_pedestrians"]) == (frames, peds), rel
        assert log.meta["split"] == "test" and log.meta["frame_step"] == 10


@needs_real
def test_real_window_counts_match_brute_force():
    for rel in ("zara1/test/crowds_zara01.txt", "eth/test/biwi_eth.txt"):
        f = ETH / rel
        (r,) = list(reader.results(f))
        bf = brute_force_windows(f)
        assert len(r.scenes) == len(bf) == count_windows(file_log(f, {}).valid), rel
        assert [int(s.scenario_id.split("@")[1]) for s in r.scenes] == [b[0] for b in bf]
        for s in r.scenes:
            assert s.valid[s.meta["focal_candidates"]].all()


@needs_real
def test_real_split_folder():
    rs = list(reader.results(ETH / "eth"))
    assert {r.item.split("/")[0] for r in rs} == {"train", "val", "test"}
    assert all(not r.skipped for r in rs)
    ids = [s.scenario_id for r in rs for s in r.scenes]
    assert len(ids) == len(set(ids))


# ------------------------------------------------------------ review fixes (readers)
def _grid_rows(n=30):
    return [(10 * k, p, 0.4 * k, float(p)) for k in range(n) for p in (1, 2)]


@pytest.mark.parametrize("extra, at, match", [
    ((85, 3, 1.0, 1.0), 40, r"line 41: frame 85 is off the file's grid of frames 0 \+ k \* 10"),
    ((-5, 3, 1.0, 1.0), 7, r"line 8: frame -5 is off the file's grid of frames 0 \+ k \* 10"),
    ((1000000, 3, 1.0, 1.0), 60,
     (r"line 61: frame 1000000 is 999710 frames from the nearest other frame: the file would "
      r"span 100001 steps")),
    ((-900000, 3, 1.0, 1.0), 0, r"line 1: frame -900000 is 900000 frames from"),
])
def test_one_bad_frame_names_its_line(tmp_path, extra, at, match):
    """One off-grid frame halved the gcd frame step, so every pedestrian had a hole at every
    other step and the whole file was lost as 'unusable'; a frame typo such as 1000000 made
    the file span 1e5 steps (seconds of window skips, huge arrays)."""
    rows = _grid_rows()
    f = _write(tmp_path / "x.txt", rows[:at] + [extra] + rows[at:])
    (r,) = list(reader.results(f))
    assert r.bad and r.scenes == []
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(f))
    assert str(e.value).startswith(str(f))
    _write(tmp_path / "ok.txt", rows)
    assert len(list(reader.scenes(tmp_path / "ok.txt"))) == 11


def test_frame_step_is_the_most_common_difference(tmp_path):
    # frames step by 10, with a gap of 30 (3 steps): still a 10-frame grid
    rows = [(f, 1, 0.1 * f, 0.0) for f in list(range(0, 200, 10)) + list(range(230, 400, 10))]
    log = file_log(_write(tmp_path / "g.txt", rows), {})
    assert log.meta["frame_step"] == 10 and log.n_steps == 40 and log.valid.sum() == len(rows)


def test_duplicate_names_the_file_line(tmp_path):
    f = tmp_path / "d.txt"
    f.write_text("0 1 1.0 2.0\n\n10 1 1.0 2.0\n0 1 1.5 2.0\n")
    with pytest.raises(BadInput, match=r"line 4: second row for pedestrian 1 in frame 0"):
        list(reader.scenes(f))


def test_real_file_with_one_off_grid_frame(tmp_path):
    from conftest import real_data

    src = real_data("eth_ucy") / "eth" / "test" / "biwi_eth.txt"
    text = src.read_text()
    n = len(text.splitlines())
    f = tmp_path / "x.txt"
    f.write_text(text + "785\t9998.0\t1.0\t1.0\n")
    with pytest.raises(BadInput, match=rf"line {n + 1}: frame 785 is off the file's grid"):
        list(reader.scenes(f))
