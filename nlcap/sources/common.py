"""Shared machinery of the dataset readers: bad-input errors, windows, the convert driver.

Every reader turns its files into *items* (an Argoverse CSV, a TFRecord record, a ScenarioNet
pickle, an ETH/UCY text file, ...). Each item is either converted (it yields one or more
:class:`~nlcap.scene.Scene` windows) or skipped with a reason, so a run always satisfies
``read == converted + skipped``. A skipped item is one of two kinds:

``bad``
    the input is broken (truncated record, CRC mismatch, missing column, unknown object
    type, NaN position, empty file, disallowed pickle class, ...). Without ``--skip-bad``
    the first one stops the run with a one-line :class:`BadInput` error naming the file,
    the record or row, and what is wrong.
``unusable``
    the input is fine but yields no scene (e.g. a log shorter than the window, or no focal
    candidate valid at t = 0 in any window). Never an error; always reported.

Windows that yield no scene inside a converted item (``window_skips``) are reported too.

A reader is a :class:`Reader`: ``units(path)`` lists picklable work units (files or record
ranges, the grain of ``--workers`` parallelism) and ``read_unit(unit, window, options)``
returns one :class:`ItemResult` per item. Most readers build a :class:`Log` (the whole
recording) per item and cut it with :func:`make_scenes`.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

from ..scene import Lane, Scene, SceneError, heading_from_positions, velocity_from_positions


class BadInput(Exception):
    """Broken input. ``str()`` is one line: ``<file>: <record/row>: <what is wrong>``."""

    def __init__(self, path: str | os.PathLike, what: str, where: str = ""):
        self.path = str(path)
        self.where = where
        self.what = what
        super().__init__(str(self))

    def __str__(self) -> str:
        what = " ".join(str(self.what).split())  # always one line
        return f"{self.path}: {self.where}: {what}" if self.where else f"{self.path}: {what}"


@dataclass(frozen=True)
class Window:
    """How to cut a log into scenes. ``None`` fields take the dataset's own protocol.

    ``past`` observed steps (t = 0 is step ``past - 1``), ``future`` predicted steps, and
    ``stride`` steps between window starts (``None``: one window at the log's start).
    """

    past: int | None = None
    future: int | None = None
    stride: int | None = None

    def __post_init__(self) -> None:
        for name in ("past", "future", "stride"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v < (0 if name == "future" else 1)):
                raise ValueError(f"window {name} must be an integer >= "
                                 f"{0 if name == 'future' else 1}, got {v}")

    def as_dict(self) -> dict[str, int | None]:
        return {"past": self.past, "future": self.future, "stride": self.stride}


@dataclass
class Log:
    """One whole recording of a source, before it is cut into windows.

    Arrays: ``positions [A, T, 2]`` (float64 world metres), ``valid [A, T]``; ``heading`` /
    ``velocity`` where the dataset provides them (otherwise ``None``: they are computed per
    window from positions, causally with the window's ``n_past``, so nothing from the future
    leaks into the past). ``time_s [T]``: per-step timestamps where steps are irregular
    (velocity then uses the true time differences). ``candidates``: focal candidates in
    priority order (the first one valid at t = 0 becomes the focal agent); with
    ``complete_candidates`` every agent valid at all steps of a window is a candidate
    (ETH/UCY). ``step_labels [T]``: names of the steps in window ids (e.g. frame numbers).
    ``lanes_at(step, focal)``: where set, each window's lanes are chosen by it, called with
    the log step of the window's t = 0 and the log index of its focal agent (e.g. the lanes
    near that agent at that step, never chosen by the future path); otherwise every window
    gets ``lanes``.
    """

    scenario_id: str
    source: str
    dt: float
    n_past: int
    track_ids: Sequence[str]
    agent_types: Sequence[str]
    positions: np.ndarray
    valid: np.ndarray
    heading: np.ndarray | None = None
    velocity: np.ndarray | None = None
    candidates: Sequence[int] = ()
    complete_candidates: bool = False
    min_candidates: int = 1
    lanes: tuple[Lane, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)
    default_future: int | None = None
    default_stride: int | None = None
    time_s: np.ndarray | None = None
    step_labels: Sequence[Any] | None = None
    lanes_at: Callable[[int, int], tuple[Lane, ...]] | None = None

    @property
    def n_steps(self) -> int:
        return int(self.positions.shape[1])


@dataclass
class ItemResult:
    """What one item gave: scenes, or the reason it was skipped."""

    item: str
    scenes: list[Scene] = field(default_factory=list)
    error: str | None = None
    bad: bool = False
    window_skips: list[tuple[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def skipped(self) -> bool:
        return self.error is not None


# ----------------------------------------------------------------------------- helpers
def causal_velocity(positions: np.ndarray, valid: np.ndarray, time_s: np.ndarray,
                    n_past: int) -> np.ndarray:
    """Velocity from displacements over the *true* step durations ``time_s`` (irregular steps).

    Same causal stencil as :func:`nlcap.scene.velocity_from_positions` (backward differences;
    a run's first step uses the forward one, except at t = 0).
    """
    disp = velocity_from_positions(positions, valid, 1.0, n_past).astype(np.float64)
    t = np.asarray(time_s, np.float64)
    n = t.shape[0]
    back = np.empty(n)
    fwd = np.empty(n)
    d = np.diff(t)
    back[1:] = d
    fwd[:-1] = d
    back[0] = d[0] if n > 1 else 1.0
    fwd[-1] = d[-1] if n > 1 else 1.0
    use_back = np.zeros(valid.shape, bool)
    use_back[:, 1:] = valid[:, 1:] & valid[:, :-1]
    denom = np.where(use_back, back[None, :], fwd[None, :])
    denom = np.where(denom > 0, denom, 1.0)
    return (disp / denom[..., None]).astype(np.float32)


def turn_from_centerline(c: np.ndarray, threshold_deg: float = 30.0) -> str:
    """Turn direction of a lane from its geometry: the heading change from its first to its
    last segment (left is counter-clockwise). ``uturn`` beyond 135 degrees."""
    c = np.asarray(c, np.float64)
    seg = np.diff(c, axis=0)
    seg = seg[np.linalg.norm(seg, axis=1) > 1e-6]
    if len(seg) < 1:
        return "unknown"
    a0 = np.arctan2(seg[0, 1], seg[0, 0])
    a1 = np.arctan2(seg[-1, 1], seg[-1, 0])
    d = np.degrees((a1 - a0 + np.pi) % (2 * np.pi) - np.pi)
    if abs(d) > 135:
        return "uturn"
    if d >= threshold_deg:
        return "left"
    if d <= -threshold_deg:
        return "right"
    return "straight"


def window_starts(n_steps: int, need: int, stride: int | None) -> list[int]:
    """Start steps of the windows of length ``need`` in a log of ``n_steps``."""
    if need > n_steps:
        return []
    if stride is None:
        return [0]
    return list(range(0, n_steps - need + 1, int(stride)))


def resolve_window(log: Log, window: Window) -> tuple[int, int, int | None]:
    """``(past, future, stride)``: the window's values, else the dataset's own."""
    native_future = log.default_future if log.default_future is not None \
        else log.n_steps - int(log.n_past)
    past = int(window.past) if window.past is not None else int(log.n_past)
    future = int(window.future) if window.future is not None else int(native_future)
    stride = window.stride if window.stride is not None else log.default_stride
    return past, max(future, 0), stride


def make_scenes(log: Log, window: Window = Window()) -> tuple[list[Scene], list[tuple[str, str]]]:
    """Cut a log into scenes. Returns the scenes and ``(window id, reason)`` for each window
    that gave none. Agents never valid inside a window are left out of its scene."""
    past, future, stride = resolve_window(log, window)
    need = past + future
    T = log.n_steps
    if need < 2:
        return [], [(log.scenario_id, f"window of {need} step(s): a scene needs at least 2")]
    starts = window_starts(T, need, stride)
    if not starts:
        return [], [(log.scenario_id, f"log has {T} steps; the window needs past {past} + "
                                      f"future {future} = {need}")]
    scenes: list[Scene] = []
    skips: list[tuple[str, str]] = []
    t0 = past - 1
    multi = stride is not None
    cand_order = [int(c) for c in log.candidates]
    for s in starts:
        label = log.step_labels[s] if log.step_labels is not None else s
        sid = f"{log.scenario_id}@{label}" if multi else log.scenario_id
        v = log.valid[:, s:s + need]
        keep = np.flatnonzero(v.any(axis=1))
        if log.complete_candidates:
            cands = [int(i) for i in keep if v[i].all()]
            if len(cands) < log.min_candidates:
                skips.append((sid, f"{len(cands)} agent(s) observed at all {need} steps "
                                   f"(need {log.min_candidates})"))
                continue
        else:
            cands = [c for c in cand_order if 0 <= c < len(v) and v[c, t0]]
            if not cands:
                skips.append((sid, "no focal candidate is valid at t = 0 "
                                   f"(step {s + t0} of the log)"))
                continue
        new_index = {int(old): k for k, old in enumerate(keep)}
        pos = log.positions[keep, s:s + need]
        val = v[keep]
        if log.heading is not None:
            heading = log.heading[keep, s:s + need]
        else:
            heading = heading_from_positions(pos, val, past)
        if log.velocity is not None:
            vel = log.velocity[keep, s:s + need]
        elif log.time_s is not None:
            vel = causal_velocity(pos, val, log.time_s[s:s + need], past)
        else:
            vel = velocity_from_positions(pos, val, log.dt, past)
        meta = dict(log.meta)
        meta["focal_candidates"] = [new_index[c] for c in cands]
        if multi:
            meta["window_start"] = int(s)
        dropped = int(log.valid.shape[0] - len(keep))
        if dropped:
            meta["agents_absent"] = dropped
        scenes.append(Scene(
            scenario_id=sid,
            source=log.source,
            dt=log.dt,
            n_past=past,
            track_ids=tuple(log.track_ids[i] for i in keep),
            agent_types=tuple(log.agent_types[i] for i in keep),
            positions=pos.astype(np.float32),
            heading=np.asarray(heading, np.float32),
            velocity=np.asarray(vel, np.float32),
            valid=val,
            focal=new_index[cands[0]],
            lanes=log.lanes if log.lanes_at is None else tuple(log.lanes_at(s + t0, cands[0])),
            meta=meta,
        ))
    return scenes, skips


def log_result(item: str, build: Callable[[], Log], window: Window,
               notes: Sequence[str] = ()) -> ItemResult:
    """Build a log and cut it, turning :class:`BadInput` / :class:`SceneError` into a
    skipped item (``bad``), and a log with no usable window into an ``unusable`` one."""
    try:
        log = build()
        scenes, skips = make_scenes(log, window)
    except BadInput as e:
        return ItemResult(item, error=str(e), bad=True)
    except SceneError as e:
        return ItemResult(item, error=f"{item}: {e}", bad=True)
    if not scenes:
        why = skips[0][1] if len(skips) == 1 else f"no usable window ({len(skips)} windows: " \
              f"{skips[0][1]}, ...)"
        return ItemResult(item, error=why, bad=False, window_skips=skips, notes=list(notes))
    return ItemResult(item, scenes=scenes, window_skips=skips, notes=list(notes))


def check_finite(path: str, arr: np.ndarray, where: Callable[[int], str], what: str) -> None:
    """Raise :class:`BadInput` naming the first row of ``arr`` ([N, ...]) with NaN / inf."""
    a = np.asarray(arr, np.float64).reshape(len(arr), -1)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise BadInput(path, f"{what} is not finite ({a[k].tolist()})", where(k))


def find_files(path: Path, patterns: Sequence[str], what: str,
               exclude: Callable[[Path], bool] | None = None) -> list[Path]:
    """``path`` itself, or the files under it matching ``patterns`` (sorted), or BadInput."""
    path = Path(path)
    if not path.exists():
        raise BadInput(path, "no such file or directory")
    if path.is_file():
        return [path]
    found: set[Path] = set()
    for pat in patterns:
        found.update(p for p in path.rglob(pat) if p.is_file())
    files = sorted(p for p in found if not (exclude and exclude(p)))
    if not files:
        raise BadInput(path, f"no {what} found (looked for {', '.join(patterns)})")
    return files


def item_name(file: Path, root: Path) -> str:
    """How an item is named in reports: its path relative to the converted folder."""
    try:
        rel = Path(file).relative_to(root)
        return str(rel) if str(rel) != "." else Path(file).name
    except ValueError:
        return str(file)


# ----------------------------------------------------------------------------- readers
class Reader:
    """A dataset reader. Subclasses set ``name``, ``title``, ``item_kind`` and implement
    :meth:`units` and :meth:`read_unit`."""

    name = ""
    title = ""
    item_kind = "item"  # what one item is, for summaries ("sequence", "record", ...)
    options_help: dict[str, str] = {}

    def units(self, path: Path, options: dict[str, Any]) -> list[Any]:
        raise NotImplementedError

    def read_unit(self, unit: Any, window: Window, options: dict[str, Any]) -> list[ItemResult]:
        raise NotImplementedError

    def notes(self, options: dict[str, Any]) -> list[str]:
        """Run-level notes for the summary (e.g. that scenes have no lanes)."""
        return []

    def results(self, path: str | os.PathLike, window: Window | None = None,
                **options: Any) -> Iterator[ItemResult]:
        for unit in self.units(Path(path), options):
            yield from self.read_unit(unit, window or Window(), options)

    def scenes(self, path: str | os.PathLike, window: Window | None = None,
               skip_bad: bool = False, **options: Any) -> Iterator[Scene]:
        """All scenes under ``path``; the first bad item raises :class:`BadInput` unless
        ``skip_bad``."""
        for r in self.results(path, window, **options):
            if r.bad and not skip_bad:
                raise bad_from_result(r)
            yield from r.scenes


class BadItem(BadInput):
    """A bad item's recorded one-line message, raised again (e.g. from a worker process)."""

    def __init__(self, message: str):
        Exception.__init__(self, message)
        self.path, self.where, self.what = "", "", message

    def __str__(self) -> str:
        return self.what


def bad_from_result(r: ItemResult) -> BadInput:
    return BadItem(r.error or f"{r.item}: bad input")


# ----------------------------------------------------------------------------- convert
def _work(args: tuple[str, Any, Window, dict[str, Any]]) -> list[ItemResult]:
    name, unit, window, options = args
    from . import get_reader

    return get_reader(name).read_unit(unit, window, options)


def _iter_results(reader: Reader, units: list[Any], window: Window, options: dict[str, Any],
                  workers: int) -> Iterator[ItemResult]:
    if workers <= 1 or len(units) <= 1:
        for u in units:
            yield from reader.read_unit(u, window, options)
        return
    # fork: workers inherit the imported readers (no start-up imports, and no re-import of
    # __main__, which fails for scripts read from stdin); spawn where fork does not exist
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    ctx = multiprocessing.get_context(method)
    chunk = max(1, min(64, len(units) // (workers * 8)))
    pool = ctx.Pool(processes=workers)
    try:
        jobs = ((reader.name, u, window, options) for u in units)
        for batch in pool.imap(_work, jobs, chunksize=chunk):
            yield from batch
        pool.close()
    finally:
        pool.terminate()
        pool.join()


@dataclass
class ConvertReport:
    """Counts and every skipped item of one conversion."""

    source: str
    path: str
    window: dict[str, int | None]
    read: int = 0
    converted: int = 0
    skipped: list[dict[str, str]] = field(default_factory=list)
    window_skips: list[dict[str, str]] = field(default_factory=list)
    scenes: int = 0
    notes: dict[str, int] = field(default_factory=dict)
    run_notes: list[str] = field(default_factory=list)
    status: str = "running"

    def add(self, r: ItemResult) -> None:
        self.read += 1
        if r.skipped:
            self.skipped.append({"item": r.item, "kind": "bad" if r.bad else "unusable",
                                 "reason": r.error or ""})
        else:
            self.converted += 1
            self.scenes += len(r.scenes)
        for wid, why in r.window_skips:
            self.window_skips.append({"item": r.item, "window": str(wid), "reason": why})
        for n in r.notes:
            self.notes[n] = self.notes.get(n, 0) + 1

    def summary(self) -> dict[str, Any]:
        kinds = {"bad": 0, "unusable": 0}
        for s in self.skipped:
            kinds[s["kind"]] += 1
        return {
            "source": self.source, "path": self.path, "window": self.window,
            "read": self.read, "converted": self.converted, "skipped": len(self.skipped),
            "skipped_bad": kinds["bad"], "skipped_unusable": kinds["unusable"],
            "scenes": self.scenes, "windows_skipped": len(self.window_skips),
            "notes": dict(self.notes), "run_notes": list(self.run_notes), "status": self.status,
        }

    def write(self, path: str | os.PathLike) -> None:
        """JSON (summary + lists) or, for a ``.csv`` name, one row per skipped item/window."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        if path.suffix.lower() == ".csv":
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["item", "window", "kind", "reason"])
                for s in self.skipped:
                    w.writerow([s["item"], "", s["kind"], s["reason"]])
                for s in self.window_skips:
                    w.writerow([s["item"], s["window"], "window", s["reason"]])
        else:
            doc = {"summary": self.summary(), "skipped": self.skipped,
                   "windows_skipped": self.window_skips}
            tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, path)


def _drop_duplicates(r: ItemResult, seen: dict[str, str], skip_bad: bool) -> None:
    """A scenario id already written (the same scenario twice: say WOMD's validation and
    validation_interactive files converted together) is refused, or with ``skip_bad`` left
    out and counted as a skipped window (an item left with no scene is skipped whole):
    scenes are found, joined with captions and scored by their id."""
    if r.skipped:
        return
    kept, dups = [], []
    for sc in r.scenes:
        first = seen.get(sc.scenario_id)
        if first is None:
            seen[sc.scenario_id] = r.item
            kept.append(sc)
            continue
        why = f"scenario id {sc.scenario_id} already converted from {first}"
        if not skip_bad:
            raise BadItem(f"{r.item}: {why} (the same scenario twice? --skip-bad keeps the "
                          "first)")
        dups.append((sc.scenario_id, why))
    if dups and not kept:  # nothing new in this item: skipped whole, with the reason
        r.error = dups[0][1] + (f" (and {len(dups) - 1} more)" if len(dups) > 1 else "")
    else:
        r.window_skips.extend(dups)
    r.scenes = kept


def convert(reader: Reader, path: str | os.PathLike, out: str | os.PathLike, *,
            window: Window = Window(), skip_bad: bool = False, workers: int = 1,
            options: dict[str, Any] | None = None, overwrite: bool = False,
            report_path: str | os.PathLike | None = None) -> ConvertReport:
    """Read ``path`` with ``reader`` and write the scenes to the dataset ``out``.

    Raises :class:`BadInput` for the first bad item unless ``skip_bad``. The report (if
    asked for) is written whatever happens. The dataset summary (``nlcap.json``) gets the
    counts under ``"convert"``.
    """
    from ..data import DatasetError, write_scenes

    options = dict(options or {})
    out = Path(out)
    if out.exists() and not overwrite:
        raise DatasetError(f"{out} already exists (pass --overwrite to replace it)")
    rep = ConvertReport(reader.name, str(path), window.as_dict())
    rep.run_notes = reader.notes(options)
    conv: dict[str, Any] = {}

    seen: dict[str, str] = {}  # scenario id -> the item that gave it

    def scenes() -> Iterator[Scene]:
        units = reader.units(Path(path), options)
        for r in _iter_results(reader, units, window, options, workers):
            _drop_duplicates(r, seen, skip_bad)
            rep.add(r)
            if r.bad and not skip_bad:
                raise bad_from_result(r)
            yield from r.scenes
        conv.update(rep.summary())
        conv["status"] = "ok"

    try:
        try:
            write_scenes(scenes(), out, overwrite=overwrite, extra={"convert": conv})
        except DatasetError:
            if rep.scenes == 0 and rep.read > 0:
                first = rep.skipped[0]["reason"] if rep.skipped else "no usable window"
                raise DatasetError(f"{path}: no scenes to write: read {rep.read} "
                                   f"{reader.item_kind}(s), {len(rep.skipped)} skipped "
                                   f"(first: {first})") from None
            raise
        rep.status = "ok"
    except BaseException as e:
        rep.status = f"failed: {e}"
        raise
    finally:
        if report_path is not None:
            rep.write(report_path)
    return rep


__all__ = [
    "BadInput", "BadItem", "ConvertReport", "ItemResult", "Log", "Reader", "Window", "causal_velocity",
    "check_finite", "convert", "find_files", "item_name", "log_result", "make_scenes",
    "turn_from_centerline", "window_starts",
]
