"""ETH / UCY pedestrians: whitespace-separated ``frame ped_id x y`` text files (metres).

The files step by 10 frames at 2.5 Hz (dt = 0.4 s). The standard protocol observes 8 steps
(3.2 s) and predicts 12 (4.8 s), leave one scene out: for each of the five splits (eth,
hotel, univ, zara1, zara2) the test folder holds that scene and train / val hold the
others. Point the reader at a split folder, a train / val / test folder or a single file;
each scene's ``meta`` names its ``split`` folder and ``scene``.

Windows: every start step (stride 1) of 20 consecutive time steps, time steps being
``(frame - first frame) / frame step`` with the frame step the file's most common
difference between consecutive frames (10 in every file of the standard sets), so a gap in
the annotation is a gap in time (never two distant frames glued together). A frame off
that grid (e.g. 785 among 780, 790, ...) is bad input naming its line, and so is a frame
so far from the others that the file would span more than ``10 * frames + 1000`` steps
(a typo such as frame 1000000). A window becomes a scene when at least ``min_complete``
pedestrians (default 1) are observed at all 20 steps; those pedestrians are the focal
candidates (the first one is ``focal``; ``meta["focal_candidates"]`` lists all, for
per-agent evaluation); the others present in the window are context with their valid
masks. Social-GAN's loader additionally requires more than one complete pedestrian
(``min_complete=2``).
Heading and velocity are computed causally from positions (no dataset velocity exists).

Each file's frame and pedestrian counts travel in ``meta`` (``file_frames``,
``file_pedestrians``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .common import BadInput, ItemResult, Log, Reader, Window, find_files, item_name, \
    log_result

DT = 0.4
N_PAST = 8
N_FUTURE = 12
SPLIT_DIRS = ("train", "val", "test")


def _locate(path: Path) -> tuple[int, str]:
    """First bad line: (1-based line number, what is wrong)."""
    with open(path, errors="replace") as f:
        for line, text in enumerate(f, start=1):
            parts = text.split()
            if not parts:
                continue
            if len(parts) != 4:
                return line, f"expected 4 columns (frame ped_id x y), got {len(parts)}"
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                return line, f"not a number in {text.strip()!r}"
            if not all(np.isfinite(vals)):
                return line, f"NaN or infinite value in {text.strip()!r}"
            if vals[0] != int(vals[0]) or vals[1] != int(vals[1]):
                return line, f"frame and ped_id must be integers, got {parts[0]} {parts[1]}"
    return 0, ""


def _line_of_row(path: Path, row: int) -> int:
    """1-based file line of data row ``row`` (0-based; blank lines skipped, as loadtxt
    does)."""
    k = -1
    with open(path, errors="replace") as f:
        for line, text in enumerate(f, start=1):
            if text.split("#", 1)[0].strip():
                k += 1
                if k == row:
                    return line
    return row + 1


def read_rows(path: Path) -> np.ndarray:
    """``[N, 4]`` float64 rows of a file (raises :class:`BadInput` naming the line)."""
    if path.stat().st_size == 0:
        raise BadInput(path, "empty file")
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError:
        line, what = _locate(path)
        raise BadInput(path, what or "unreadable", f"line {line}" if line else "") from None
    if a.size == 0:
        raise BadInput(path, "no rows")
    if a.shape[1] != 4:
        line, what = _locate(path)
        raise BadInput(path, what or f"expected 4 columns, got {a.shape[1]}",
                       f"line {line}" if line else "")
    if not np.isfinite(a).all() or (a[:, :2] != np.round(a[:, :2])).any():
        line, what = _locate(path)
        raise BadInput(path, what or "NaN or infinite value", f"line {line}" if line else "")
    return a


def scene_name(path: Path) -> tuple[str, str | None]:
    stem = path.stem
    for suf in ("_train", "_val", "_test"):
        if stem.endswith(suf):
            stem = stem[: -len(suf)]
    split = path.parent.name if path.parent.name in SPLIT_DIRS else None
    return stem, split


def file_log(path: Path, options: dict[str, Any], item: str | None = None) -> Log:
    a = read_rows(path)
    frames = a[:, 0].astype(np.int64)
    peds = a[:, 1].astype(np.int64)
    uf = np.unique(frames)
    diffs = np.diff(uf)
    step = 1
    if len(diffs):
        d, n = np.unique(diffs, return_counts=True)
        step = int(d[np.argmax(n)])  # the most common step (the smallest among ties)
        phase, n = np.unique(uf % step, return_counts=True)
        off = frames % step != phase[np.argmax(n)]
        if off.any():
            r = int(np.argmax(off))
            raise BadInput(path, f"frame {frames[r]} is off the file's grid of frames "
                                 f"{int(phase[np.argmax(n)])} + k * {step}",
                           f"line {_line_of_row(path, r)}")
    T = int((uf[-1] - uf[0]) // step) + 1
    if T > 10 * len(uf) + 1000:
        g = int(np.argmax(diffs))  # the largest gap: the outlier is on its smaller side
        f = int(uf[g + 1] if g + 1 >= len(uf) - (g + 1) else uf[g])
        r = int(np.argmax(frames == f))
        raise BadInput(path, f"frame {f} is {int(diffs[g])} frames from the nearest other "
                             f"frame: the file would span {T} steps of {step} frames for "
                             f"{len(uf)} distinct frames (a typo?)",
                       f"line {_line_of_row(path, r)}")
    t = (frames - uf[0]) // step
    ids, inv = np.unique(peds, return_inverse=True)
    key = inv.astype(np.int64) * T + t
    uk, first = np.unique(key, return_index=True)
    if len(uk) < len(key):
        r = int(np.setdiff1d(np.arange(len(key)), first).min())
        raise BadInput(path, f"second row for pedestrian {peds[r]} in frame {frames[r]}",
                       f"line {_line_of_row(path, r)}")
    pos = np.zeros((len(ids), T, 2))
    valid = np.zeros((len(ids), T), bool)
    pos[inv, t] = a[:, 2:4]
    valid[inv, t] = True
    name, split = scene_name(path)
    meta = {"file": path.name, "scene": name, "split": split, "frame_step": step,
            "file_frames": int(len(uf)), "file_pedestrians": int(len(ids))}
    return Log(
        scenario_id=str(Path(item).with_suffix("")) if item else name, source="eth_ucy",
        dt=DT, n_past=N_PAST, track_ids=[str(i) for i in ids],
        agent_types=["pedestrian"] * len(ids), positions=pos, valid=valid,
        complete_candidates=True, min_candidates=int(options.get("min_complete", 1)),
        meta=meta, default_future=N_FUTURE, default_stride=1,
        step_labels=[int(uf[0] + k * step) for k in range(T)],
    )


def count_windows(valid: np.ndarray, past: int = N_PAST, future: int = N_FUTURE,
                  stride: int = 1, min_complete: int = 1) -> int:
    """Number of windows with at least ``min_complete`` agents valid at every step."""
    need = past + future
    T = valid.shape[1]
    if T < need:
        return 0
    c = np.concatenate([np.zeros((valid.shape[0], 1), np.int64),
                        np.cumsum(valid, axis=1, dtype=np.int64)], axis=1)
    full = (c[:, need:] - c[:, :-need]) == need  # [A, T - need + 1]
    per_start = full.sum(axis=0)[::stride]
    return int((per_start >= min_complete).sum())


class EthUcyReader(Reader):
    name = "eth_ucy"
    title = "ETH / UCY pedestrian text files (frame ped_id x y)"
    item_kind = "file"
    options_help = {"min_complete": "pedestrians observed at all steps a window needs "
                                    "(default 1; Social-GAN: 2)"}

    def units(self, path: Path, options: dict[str, Any]) -> list[Any]:
        root = Path(path)
        files = find_files(root, ["*.txt"], "pedestrian text files")
        base = root if root.is_dir() else root.parent
        return [(str(f), item_name(f, base)) for f in files]

    def read_unit(self, unit: Any, window: Window, options: dict[str, Any]) -> list[ItemResult]:
        file, name = unit
        return [log_result(name, lambda: file_log(Path(file), options, name), window)]


READER = EthUcyReader()
