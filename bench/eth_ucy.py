"""ETH/UCY pedestrian benchmark: the standard leave-one-scene-out protocol.

    python bench/eth_ucy.py [--quick] [--json] [--splits eth,hotel] [--rows cv,lstm,mha,ours]

Protocol (printed with every table):

* data: ``../shared/data/real/eth_ucy`` (Trajectron++'s ``experiments/pedestrians/raw``
  copy), five splits (eth, hotel, univ, zara1, zara2); for each split train on its
  ``train/`` files, validate on its ``val/`` files, test on its ``test/`` files (the scene
  left out);
* windows: 8 observed + 12 predicted steps at 2.5 Hz (3.2 s / 4.8 s), every start step
  (stride 1); a (window, pedestrian) pair counts when the pedestrian is annotated at all 20
  steps, and each such pedestrian is predicted once, as the focal agent of its own copy of
  the window (the other pedestrians present at t = 0 are context, nearest 3);
* metrics: per pedestrian, best of K = 20 samples (K = 1 for constant velocity),
  independent minima (minADE over the 12 steps and minFDE at the last one, each minimised
  separately over the samples, as Social-GAN / Trajectron++ / AgentFormer / MID / LED
  tables do), metres, averaged over the pedestrians of the split; "avg" is the mean of
  the five split values (as the published tables average);
* no future information reaches the inputs: the readers compute heading and velocity from
  past positions only (backward differences; t = 0 never looks ahead), the model reads only
  the observed 8 steps, and this script blanks the future of every batch (zeros, masked)
  before calling the model, so nothing it could read holds a future value
  (Trajectron++'s velocity leak, their issue #53, moved ETH from 0.43 to 0.67 ADE);
* training (lstm, mha, ours): Adam 1e-3, the min-of-N ADE loss with N = 20 (the variety
  loss of Social-GAN, matching K), GAN loss, caption cross-entropy for ``ours``; only the
  focal pedestrian's future is a training target (context futures are masked), because
  the protocol scores each pedestrian on its own;
* ``ours``: the synthetic language, with thresholds for walking people (see
  :func:`pedestrian_labeller`): MoveFast / MoveSlow / Stop, SpeedUp / SlowDown, TurnLeft /
  TurnRight, Follow / Yield Agent#k; no lane words (no maps). At test time the model samples
  its own descriptions (no reference description is given to it).

Settings (printed with every table): the ``standard`` one trains each row for 6 epochs
(batch 32) on a random 8,000 of the split's 10k-30k training pedestrian-windows and tests on
every test pedestrian; ``--train-scenes 0`` trains on all of them. ``--quick`` is a small,
honest setting for CI: 500 training pedestrian-windows, 2 epochs, 300 random test
pedestrians per split; its numbers are NOT comparable to the published rows.

Intermediate datasets and runs are cached under ``--work`` (default
``runs/bench_eth_ucy``), keyed by a hash of the settings and the source files; an
interrupted run resumes from its last checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "real" / "eth_ucy"
SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")
ROWS = ("cv", "lstm", "mha", "ours")
ROW_NAMES = {"cv": "constant_velocity", "lstm": "lstm", "mha": "mha", "ours": "ours"}
N_PAST, N_FUTURE, DT = 8, 12, 0.4
K = 20

#: Published rows, same protocol (best of 20, 8 -> 12 at 2.5 Hz, leave one scene out),
#: ADE / FDE in metres per split and their average, as LED (Mao et al., CVPR 2023, Table 1)
#: quotes them. Trajectron++'s row is the one LED quotes; Trajectron++'s repository gives
#: its numbers before and after fixing a velocity leak (issue #53).
PUBLISHED: dict[str, dict[str, tuple[float, float]]] = {
    "Social-GAN": {"eth": (0.87, 1.62), "hotel": (0.67, 1.37), "univ": (0.76, 1.52),
                   "zara1": (0.35, 0.68), "zara2": (0.42, 0.84), "avg": (0.61, 1.21)},
    "Trajectron++": {"eth": (0.61, 1.03), "hotel": (0.20, 0.28), "univ": (0.30, 0.55),
                     "zara1": (0.24, 0.41), "zara2": (0.18, 0.32), "avg": (0.30, 0.51)},
    "AgentFormer": {"eth": (0.45, 0.75), "hotel": (0.14, 0.22), "univ": (0.25, 0.45),
                    "zara1": (0.18, 0.30), "zara2": (0.14, 0.24), "avg": (0.23, 0.39)},
    "MID": {"eth": (0.39, 0.66), "hotel": (0.13, 0.22), "univ": (0.22, 0.45),
            "zara1": (0.17, 0.30), "zara2": (0.13, 0.27), "avg": (0.21, 0.38)},
    "LED": {"eth": (0.39, 0.58), "hotel": (0.11, 0.17), "univ": (0.26, 0.43),
            "zara1": (0.18, 0.26), "zara2": (0.13, 0.22), "avg": (0.21, 0.33)},
}
GOAL = {"beat_every_split": ("Social-GAN", "constant_velocity"), "aim_avg": (0.25, 0.45)}

PROTOCOL = (
    "ETH/UCY leave-one-scene-out: train on each split's train/ files, validate on val/, "
    "test on test/; 8 observed + 12 predicted steps at 2.5 Hz (stride-1 windows); every "
    "pedestrian annotated at all 20 steps is predicted once (as the focal agent); best of "
    "K=20 samples per pedestrian (K=1 for constant velocity), independent minima, minADE "
    "over 12 steps / minFDE at step 12, metres; avg = mean of the 5 splits; inputs are "
    "the 8 observed steps only (futures blanked before the model is called; velocities "
    "from past positions only)")


# ----------------------------------------------------------------------------- settings
@dataclass
class Settings:
    data: str = str(DEFAULT_DATA)
    work: str = str(ROOT / "runs" / "bench_eth_ucy")
    splits: tuple[str, ...] = SPLITS
    rows: tuple[str, ...] = ROWS
    epochs: int = 6
    batch_size: int = 32
    # random training (window, pedestrian) pairs per split (None: all 10k-30k of them;
    # stride-1 windows overlap in 19 of 20 steps, so a subset loses little)
    train_scenes: int | None = 8000
    val_scenes: int | None = 1000  # validation pedestrians per split (random subset)
    test_agents: int | None = None  # None: every test pedestrian
    k: int = K
    train_samples: int = K  # N of the min-of-N training loss
    gan: bool = True
    seed: int = 0
    threads: int = 1
    setting: str = "standard"

    @classmethod
    def quick(cls, **kw: Any) -> "Settings":
        base = dict(epochs=2, batch_size=32, train_scenes=500, val_scenes=100,
                    test_agents=300, setting="quick")
        base.update({k: v for k, v in kw.items() if v is not None})
        return cls(**base)

    def validate(self) -> None:
        bad = sorted(set(self.splits) - set(SPLITS))
        if bad:
            raise ValueError(f"unknown splits {bad}; choose from {list(SPLITS)}")
        bad = sorted(set(self.rows) - set(ROWS))
        if bad:
            raise ValueError(f"unknown rows {bad}; choose from {list(ROWS)}")
        for name in ("epochs", "batch_size", "k", "train_samples", "threads"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("train_scenes", "val_scenes", "test_agents"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ValueError(f"{name} must be positive, got {v}")
        if not Path(self.data).is_dir():
            raise ValueError(f"{self.data}: no ETH/UCY folder here (expected <split>/"
                             "{train,val,test}/*.txt)")
        for sp in self.splits:
            for part in ("train", "val", "test"):
                if not (Path(self.data) / sp / part).is_dir():
                    raise ValueError(f"{Path(self.data) / sp / part}: missing (expected the "
                                     "standard leave-one-out layout)")

    def describe(self) -> str:
        def sub(v: int | None) -> str:
            return "all" if v is None else f"{v} random"

        return (f"{self.setting}: {self.epochs} epochs, batch {self.batch_size}, training "
                f"pedestrian-windows per split: {sub(self.train_scenes)}, validation: "
                f"{sub(self.val_scenes)}, test pedestrians: "
                f"{sub(self.test_agents)}, K={self.k}, training min-of-"
                f"{self.train_samples}, GAN {'on' if self.gan else 'off'}, seed {self.seed}")


def pedestrian_labeller():
    """The synthetic-language thresholds for walking people (SI units, any dt).

    Typical walking is 1.0-1.5 m/s; at 2.5 Hz a window of 3 steps (1.2 s) is the shortest
    that averages out annotation jitter. MoveFast from 1.6 m/s (brisk walking, running),
    Stop below 0.3 m/s; SpeedUp / SlowDown at 0.25 m/s^2 sustained over 1.2 s before and
    after; turns at 10 deg/s sustained the same way; Follow within 4 m in a 0.6 m
    corridor for 1.6 s; Yield with 0.5 m paths, 0.8 s apart, slowing by 0.25 m/s. Standing
    people are described (Stop): ``min_displacement`` 0. No lanes.
    """
    from nlcap.annotation.synthetic import SyntheticConfig

    return SyntheticConfig(
        use_lanes=False, min_displacement=0.0,
        fast_speed=1.6, fast_hysteresis=0.15, slow_speed=0.3, stop_hysteresis=0.1,
        speed_smooth=0.8, accel=0.25, accel_window=1.2, accel_std=0.6,
        turn_rate=10.0, turn_window=1.2, turn_std=40.0, heading_min_speed=0.3,
        follow_max_gap=4.0, follow_max_heading_diff=30.0, follow_lateral=0.6,
        follow_min_duration=1.6, yield_buffer=0.5, yield_time_gap=0.8, yield_prefix=1.0,
        yield_initial_distance=1.0, yield_slow_window=2.0, yield_min_slowdown=0.25,
        yield_stop_speed=0.3, yield_time_step=0.4, yield_extend=0.0, yield_extend_speed=0.5)


# ----------------------------------------------------------------------------- data
def read_windows(folder: Path) -> tuple[list, dict[str, Any]]:
    """All 8 + 12 windows of the files under ``folder`` (stride 1) and the reader's counts.

    A broken file stops the benchmark with the reader's one-line error (file, line, what).
    """
    from nlcap.sources.common import Window, bad_from_result
    from nlcap.sources.eth_ucy import READER

    scenes: list = []
    files = window_skips = 0
    for r in READER.results(folder, Window(past=N_PAST, future=N_FUTURE, stride=1)):
        files += 1
        if r.bad:
            raise bad_from_result(r)
        scenes.extend(r.scenes)
        window_skips += len(r.window_skips)
    return scenes, {"files": files, "windows": len(scenes), "windows_without_complete_"
                    "pedestrian": window_skips}


def agent_pairs(scenes: Sequence) -> list[tuple[int, int]]:
    """(window index, pedestrian index) of every complete pedestrian of every window."""
    return [(w, int(c)) for w, s in enumerate(scenes)
            for c in s.meta.get("focal_candidates", [s.focal])]


def focal_copy(scene, agent: int):
    """The window with ``agent`` as its focal agent (id ``<window id>#<track id>``)."""
    meta = dict(scene.meta)
    meta["focal_candidates"] = [int(agent)]
    return scene.replace(focal=int(agent),
                         scenario_id=f"{scene.scenario_id}#{scene.track_ids[agent]}", meta=meta)


def per_agent(scenes: Sequence, pairs: Sequence[tuple[int, int]] | None = None) -> Iterator:
    """One scene per (window, complete pedestrian): that pedestrian as the focal agent."""
    for w, c in (agent_pairs(scenes) if pairs is None else pairs):
        yield focal_copy(scenes[w], c)


def count_agent_windows(path: str | Path) -> int:
    """Pedestrian-windows the protocol predicts in a file or folder."""
    scenes, _ = read_windows(Path(path))
    return sum(len(s.meta["focal_candidates"]) for s in scenes)


def focal_target_only(scene):
    """The scene with every non-focal agent's future masked (loss on the focal agent only).

    Only future steps change; the observed past (all the model reads) is untouched.
    """
    valid = scene.valid.copy()
    others = np.arange(scene.n_agents) != scene.focal
    valid[others, scene.n_past:] = False
    return scene.replace(valid=valid)


def subsample(items: list, n: int | None, seed: int, salt: str) -> list:
    if n is None or n >= len(items):
        return items
    h = int.from_bytes(hashlib.sha256(f"{seed}:{salt}".encode()).digest()[:8], "little")
    rng = np.random.default_rng(h)
    keep = np.sort(rng.choice(len(items), n, replace=False))
    return [items[i] for i in keep]


def _files_key(folder: Path) -> list[tuple[str, int, int]]:
    return [(str(p.relative_to(folder)), p.stat().st_size, int(p.stat().st_mtime))
            for p in sorted(folder.rglob("*.txt"))]


def prepare_split(st: Settings, split: str, log=print) -> dict[str, Any]:
    """Build (or reuse) the train / val / test datasets of one split; returns their paths
    and counts."""
    from nlcap.annotation.synthetic import annotate, description_stats
    from nlcap.data import add_columns, write_scenes

    src = Path(st.data) / split
    lab = pedestrian_labeller()
    key_doc = {"files": _files_key(src), "train_scenes": st.train_scenes,
               "val_scenes": st.val_scenes, "test_agents": st.test_agents, "seed": st.seed,
               "labeller": lab.to_dict(), "format": 2}
    key = hashlib.sha256(json.dumps(key_doc, sort_keys=True).encode()).hexdigest()[:12]
    out = Path(st.work) / "data" / f"{split}-{key}"
    info_file = out / "prepared.json"
    if info_file.is_file():
        return json.loads(info_file.read_text())
    t = time.perf_counter()
    tmp = out.parent / f".{out.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    info: dict[str, Any] = {"split": split, "key": key}
    for part in ("train", "val", "test"):
        windows, counts = read_windows(src / part)
        pairs = agent_pairs(windows)
        counts["pedestrian_windows"] = len(pairs)
        limit = {"train": st.train_scenes, "val": st.val_scenes, "test": st.test_agents}[part]
        pairs = subsample(pairs, limit, st.seed, f"{split}/{part}")
        agents = list(per_agent(windows, pairs))
        counts["used"] = len(agents)
        if part == "train":
            ann = annotate(agents, lab, seed=st.seed)
            stats = description_stats([[d[s.focal]] for s, d in zip(agents, ann.descriptions)])
            counts["focal_descriptions"] = {k: stats[k] for k in (
                "trajectories", "with_description", "referring_to_agents", "avg_tokens")}
            counts["focal_token_counts"] = {w: n for w, n in stats["token_counts"].items() if n}
            descriptions = ann.descriptions
        if part in ("train", "val"):
            agents = [focal_target_only(s) for s in agents]
        write_scenes(agents, tmp / part)
        if part == "train":
            from datasets import Sequence as Seq, Value

            add_columns(tmp / part, {"descriptions": descriptions},
                        summary_update={"synthetic": {"config": lab.to_dict(), "seed": st.seed,
                                                      "labeller": "bench/eth_ucy.py "
                                                      "pedestrian_labeller"}},
                        features={"descriptions": Seq(Seq(Value("string")))})
        info[part] = {"path": str(out / part), **counts}
    info["seconds"] = round(time.perf_counter() - t, 1)
    (tmp / "prepared.json").write_text(json.dumps(info, indent=1))
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    log(f"[{split}] prepared in {info['seconds']} s: train {info['train']['used']} / val "
        f"{info['val']['used']} / test {info['test']['used']} pedestrian-windows")
    return info


# ----------------------------------------------------------------------------- evaluate
def blank_future(batch):
    """The batch with its future zeroed and masked: what the model may see."""
    import torch

    return dataclasses.replace(batch, future=torch.zeros_like(batch.future),
                               future_valid=torch.zeros_like(batch.future_valid),
                               tokens=None, has_tokens=None)


def evaluate_focal(ds, model=None, k: int = K, seed: int = 0, batch_size: int = 128
                   ) -> dict[str, Any]:
    """Best-of-``k`` minADE / minFDE of the focal pedestrian of every scene of ``ds``
    (``model`` None: constant velocity, K = 1). Deterministic for a seed."""
    import torch

    from nlcap import metrics as M
    from nlcap.data import BatchConfig
    from nlcap.evaluate import constant_velocity
    from nlcap.train import ArrayCache

    bcfg = model.config.batch_config() if model is not None else BatchConfig()
    cache = ArrayCache(ds, range(len(ds)), bcfg, None)
    g = torch.Generator().manual_seed(seed)
    if model is not None:
        model.eval()
    ades, fdes = [], []
    with torch.no_grad():
        for s in range(0, len(cache), batch_size):
            b = cache.batch(list(range(s, min(len(cache), s + batch_size))))
            gt = b.future[:, 0].numpy()
            fv = b.future_valid[:, 0].numpy()
            if not fv.all():
                raise ValueError(f"{ds.path}: a focal pedestrian is not observed at all "
                                 "future steps (the protocol predicts complete ones only)")
            seen = blank_future(b)
            if model is None:
                pred = constant_velocity(seen)[:, 0]
            else:
                pred = model(seen, k, generator=g).trajectories[:, 0].numpy()
            ade, fde = M.min_ade_fde(pred, gt, fv, gt.shape[1] - 1, "independent")
            ades.append(ade)
            fdes.append(fde)
    ade = np.concatenate(ades)
    fde = np.concatenate(fdes)
    return {"minADE": float(ade.mean()), "minFDE": float(fde.mean()), "agents": int(len(ade)),
            "k": 1 if model is None else k}


# ----------------------------------------------------------------------------- run
def _code_fingerprint() -> str:
    """A hash of the nlcap package's Python sources: the key of a reusable training run
    includes it, so that a run trained by other code is never reported as this code's."""
    import nlcap

    h = hashlib.sha256()
    root = Path(nlcap.__file__).parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def _train_row(st: Settings, info: dict[str, Any], row: str, log=print):
    import torch

    from nlcap.model import NlcapModel
    from nlcap.train import TrainConfig, train

    over = {"decoder": row} if row in ("lstm", "mha") else {}
    cfg = TrainConfig(data=info["train"]["path"], val_data=info["val"]["path"],
                      train_split="all", epochs=st.epochs, batch_size=st.batch_size,
                      seed=st.seed, n_samples=st.train_samples, gan=st.gan, progress=False,
                      out="", **over)
    doc = {k: v for k, v in asdict(cfg).items() if k != "out"}
    doc["code"] = _code_fingerprint()  # a run of other code is not reused
    rkey = hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:12]
    out = Path(st.work) / "runs" / f"{info['split']}-{row}-{rkey}"
    cfg.out = str(out)
    state_file = out / "trainer_state.json"
    done = state_file.is_file() and json.loads(state_file.read_text()).get("epoch") == st.epochs
    t = time.perf_counter()
    if not done:
        if out.exists() and not state_file.is_file():
            shutil.rmtree(out)  # a run that never finished its first epoch
        torch.manual_seed(st.seed)
        train(cfg, resume=state_file.is_file())
    secs = round(time.perf_counter() - t, 1)
    state = json.loads(state_file.read_text())
    hist = state["history"][-1] if state["history"] else {}
    model = NlcapModel.from_pretrained(out / "checkpoint")
    log(f"[{info['split']}] {row}: {'trained' if not done else 'reused'} {out.name} "
        f"({secs} s; last val min-of-{st.train_samples} ADE "
        f"{hist.get('val_min_ade_joint', float('nan')):.3f})")
    return model, {"run": str(out), "train_seconds": secs, "reused": done,
                   "val_min_ade": hist.get("val_min_ade_joint")}


def run(st: Settings, log=print) -> dict[str, Any]:
    """The whole benchmark; returns the JSON document (see :func:`format_table`)."""
    import torch

    from nlcap.data import load_scenes
    from transformers.utils import logging as tl

    tl.disable_progress_bar()
    tl.set_verbosity_error()
    st.validate()
    torch.set_num_threads(st.threads)
    t0 = time.perf_counter()
    rows: dict[str, dict[str, Any]] = {r: {"model": ROW_NAMES[r], "splits": {}} for r in st.rows}
    data_info: dict[str, Any] = {}
    for split in st.splits:
        info = prepare_split(st, split, log)
        data_info[split] = {p: {k: v for k, v in info[p].items() if k != "path"}
                            for p in ("train", "val", "test")}
        test = load_scenes(info["test"]["path"])
        for row in st.rows:
            t = time.perf_counter()
            if row == "cv":
                res = evaluate_focal(test, None, seed=st.seed)
                extra: dict[str, Any] = {}
            else:
                model, extra = _train_row(st, info, row, log)
                res = evaluate_focal(test, model, st.k, seed=st.seed)
            res["eval_seconds"] = round(time.perf_counter() - t - extra.get("train_seconds", 0), 1)
            rows[row]["splits"][split] = {**res, **extra}
            log(f"[{split}] {ROW_NAMES[row]}: minADE {res['minADE']:.3f} minFDE "
                f"{res['minFDE']:.3f} over {res['agents']} pedestrians (K={res['k']})")
    for r in rows.values():
        vals = list(r["splits"].values())
        if len(vals) == len(SPLITS):
            r["avg"] = {"minADE": float(np.mean([v["minADE"] for v in vals])),
                        "minFDE": float(np.mean([v["minFDE"] for v in vals]))}
    doc = {
        "benchmark": "eth_ucy", "protocol": PROTOCOL, "setting": st.setting,
        "settings": asdict(st), "settings_text": st.describe(),
        "date": datetime.date.today().isoformat(),
        "seconds": round(time.perf_counter() - t0, 1), "data": data_info,
        "rows": list(rows.values()),
        "published": [{"model": m, "splits": {s: {"minADE": v[0], "minFDE": v[1]}
                                              for s, v in d.items() if s != "avg"},
                       "avg": {"minADE": d["avg"][0], "minFDE": d["avg"][1]}}
                      for m, d in PUBLISHED.items()],
        "published_source": "as LED (Mao et al., CVPR 2023, Table 1) quotes them",
    }
    doc["goal"] = goal_check(doc)
    return doc


def goal_check(doc: dict[str, Any]) -> dict[str, Any]:
    """Whether ``ours`` beats Social-GAN and constant velocity on every split (ADE and FDE)."""
    rows = {r["model"]: r for r in doc["rows"]}
    ours = rows.get("ours")
    if ours is None:
        return {"checked": False, "why": "no ours row"}
    out: dict[str, Any] = {"checked": True}
    refs = {"Social-GAN": {s: {"minADE": v[0], "minFDE": v[1]}
                           for s, v in PUBLISHED["Social-GAN"].items()}}
    if "constant_velocity" in rows:
        refs["constant_velocity"] = rows["constant_velocity"]["splits"]
    for name, ref in refs.items():
        per = {}
        for s, v in ours["splits"].items():
            if s in ref:
                per[s] = bool(v["minADE"] < ref[s]["minADE"] and v["minFDE"] < ref[s]["minFDE"])
        out[f"beats_{name}"] = per
        out[f"beats_{name}_every_split"] = bool(per) and all(per.values()) \
            and len(per) == len(SPLITS)
    if "avg" in ours:
        a, f = GOAL["aim_avg"]
        out["aim_avg_met"] = bool(ours["avg"]["minADE"] <= a and ours["avg"]["minFDE"] <= f)
    return out


def _cell(v: dict[str, float] | None) -> str:
    return f"{v['minADE']:.2f}/{v['minFDE']:.2f}" if v else "-"


def format_table(doc: dict[str, Any]) -> str:
    splits = list(SPLITS)
    w = 12
    head = f"{'model':22s}" + "".join(f"{s:>{w}s}" for s in splits + ["avg"])
    lines = [f"ETH/UCY, minADE/minFDE (m), {doc['date']}", "protocol: " + doc["protocol"],
             "setting: " + doc["settings_text"]]
    if doc["setting"] == "quick":
        lines.append("NOTE: the quick setting (small subsets, 2 epochs): a smoke test, NOT "
                     "comparable to the published rows")
    lines += ["", head, "-" * len(head)]
    for r in doc["rows"]:
        k = "K=1" if r["model"] == "constant_velocity" else f"K={doc['settings']['k']}"
        lines.append(f"{r['model'] + ' (' + k + ')':22s}" + "".join(
            f"{_cell(r['splits'].get(s)):>{w}s}" for s in splits) + f"{_cell(r.get('avg')):>{w}s}")
    reused = [f"{r['model']}/{sp}" for r in doc["rows"] for sp, v in r["splits"].items()
              if v.get("reused")]
    if reused:
        lines.append(f"reused runs (trained earlier by the same code and settings; their "
                     f"training time is not in 'seconds'): {', '.join(reused)}")
    lines.append(f"-- published, K=20 ({doc['published_source']})")
    for r in doc["published"]:
        lines.append(f"{r['model']:22s}" + "".join(
            f"{_cell(r['splits'].get(s)):>{w}s}" for s in splits) + f"{_cell(r['avg']):>{w}s}")
    g = doc.get("goal", {})
    if g.get("checked"):
        for name in ("Social-GAN", "constant_velocity"):
            per = g.get(f"beats_{name}")
            if per is not None:
                won = [s for s, ok in per.items() if ok]
                lines.append(f"ours beats {name} (ADE and FDE) on {len(won)}/{len(per)} "
                             f"measured splits: {', '.join(won) or 'none'}")
        if "aim_avg_met" in g:
            lines.append(f"aim avg <= {GOAL['aim_avg'][0]}/{GOAL['aim_avg'][1]}: "
                         f"{'met' if g['aim_avg_met'] else 'not met'}")
    counts = []
    for s, d in doc["data"].items():
        counts.append(f"{s}: train {d['train']['used']}/{d['train']['pedestrian_windows']}, "
                      f"test {d['test']['used']}/{d['test']['pedestrian_windows']}")
    lines.append("pedestrian-windows used/available: " + "; ".join(counts))
    lines.append(f"total {doc['seconds']} s")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI
def _csv(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="ETH/UCY leave-one-scene-out benchmark "
                                 "(best of 20, 8 -> 12 steps at 2.5 Hz).")
    ap.add_argument("--quick", action="store_true",
                    help="small honest setting for CI (subsets, 2 epochs; labelled as such)")
    ap.add_argument("--json", action="store_true", help="print the JSON document")
    ap.add_argument("--data", default=str(DEFAULT_DATA), help="ETH/UCY folder (<split>/"
                    "{train,val,test}/*.txt)")
    ap.add_argument("--work", default=str(ROOT / "runs" / "bench_eth_ucy"),
                    help="cache of datasets and runs")
    ap.add_argument("--splits", type=_csv, default=SPLITS, help="comma-separated")
    ap.add_argument("--rows", type=_csv, default=ROWS, help="comma-separated: cv,lstm,mha,ours")
    ap.add_argument("--epochs", type=int)
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--train-scenes", type=int,
                    help="random training pedestrian-windows per split (0: all; default 8000)")
    ap.add_argument("--val-scenes", type=int)
    ap.add_argument("--test-agents", type=int,
                    help="random test pedestrians per split (0: all, the default)")
    ap.add_argument("--no-gan", action="store_true")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--threads", type=int, help="torch threads (default 1)")
    ap.add_argument("--out", help="also write the JSON document here")
    a = ap.parse_args(argv)
    kw = dict(data=a.data, work=a.work, splits=a.splits, rows=a.rows, epochs=a.epochs,
              batch_size=a.batch_size, train_scenes=a.train_scenes, val_scenes=a.val_scenes,
              test_agents=a.test_agents, seed=a.seed, threads=a.threads,
              gan=False if a.no_gan else None)
    if a.quick:
        st = Settings.quick(**kw)
    else:
        st = Settings(**{k: v for k, v in kw.items() if v is not None})
        if any(v is not None for v in (a.train_scenes, a.val_scenes, a.test_agents, a.epochs,
                                       a.batch_size)) or a.no_gan:
            st.setting = "custom"
    for name in ("train_scenes", "val_scenes", "test_agents"):
        if getattr(st, name) == 0:
            setattr(st, name, None)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    from nlcap.data import DatasetError
    from nlcap.sources.common import BadInput

    try:
        doc = run(st, log)
    except (ValueError, BadInput, DatasetError) as e:
        print(f"bench/eth_ucy.py: error: {e}", file=sys.stderr)
        return 1
    doc["command"] = "python bench/eth_ucy.py " + " ".join(argv if argv is not None
                                                            else sys.argv[1:])
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(doc, indent=1))
    print(json.dumps(doc, indent=1) if a.json else format_table(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
