"""Storage of scenes as a Hugging Face ``datasets`` Arrow dataset, and batching.

On disk a dataset directory is what :meth:`datasets.Dataset.save_to_disk` writes (Arrow
files, memory-mapped on load) plus ``nlcap.json`` with the summary (scene count,
fingerprint, format version). Writes go to a temporary sibling directory that is renamed
into place only when complete: an interrupted run never leaves a half dataset.

Row layout (one row per scene); arrays are stored flat with their shape fields::

    scenario_id str, source str, dt f64, n_past i32, n_agents i32, n_steps i32, focal i32,
    track_ids [str], agent_types [str],
    positions [f32] (A*T*2), heading [f32] (A*T), velocity [f32] (A*T*2), valid [bool] (A*T),
    lanes [{id, centerline [f32] (P*2), is_intersection, turn_direction,
            predecessors [str], successors [str], left_neighbor, right_neighbor}],
    meta str (JSON)

Later stages add columns (e.g. ``descriptions`` from the annotators) with
:func:`add_columns`, which rewrites the dataset atomically.
"""

from __future__ import annotations

import contextlib
import gc
import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from .scene import AGENT_TYPES, Lane, Scene, SceneError, to_frame

FORMAT_VERSION = 1
SUMMARY_FILE = "nlcap.json"


class DatasetError(RuntimeError):
    """A dataset directory that cannot be read or written; the message names the path."""


@contextlib.contextmanager
def gc_paused():
    """The cyclic garbage collector paused, and restored after (nested uses are fine).

    For code that builds many objects holding no reference cycles (scenes and their lanes,
    token lists): with the collector on, each of its full passes re-traverses everything
    the process holds so far, so the cost grows with what has been built (annotating
    26,000 scenes: 13.6 s with it, 9.8 s without)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def _features():
    from datasets import Features, Sequence as Seq, Value

    lane = {
        "id": Value("string"),
        "centerline": Seq(Value("float32")),
        "is_intersection": Value("bool"),
        "turn_direction": Value("string"),
        "predecessors": Seq(Value("string")),
        "successors": Seq(Value("string")),
        "left_neighbor": Value("string"),
        "right_neighbor": Value("string"),
    }
    return Features({
        "scenario_id": Value("string"),
        "source": Value("string"),
        "dt": Value("float64"),
        "n_past": Value("int32"),
        "n_agents": Value("int32"),
        "n_steps": Value("int32"),
        "focal": Value("int32"),
        "track_ids": Seq(Value("string")),
        "agent_types": Seq(Value("string")),
        "positions": Seq(Value("float32")),
        "heading": Seq(Value("float32")),
        "velocity": Seq(Value("float32")),
        "valid": Seq(Value("bool")),
        "lanes": [lane],
        "meta": Value("string"),
    })


def scene_to_row(s: Scene) -> dict[str, Any]:
    return {
        "scenario_id": s.scenario_id,
        "source": s.source,
        "dt": s.dt,
        "n_past": s.n_past,
        "n_agents": s.n_agents,
        "n_steps": s.n_steps,
        "focal": s.focal,
        "track_ids": list(s.track_ids),
        "agent_types": list(s.agent_types),
        "positions": s.positions.reshape(-1),
        "heading": s.heading.reshape(-1),
        "velocity": s.velocity.reshape(-1),
        "valid": s.valid.reshape(-1),
        "lanes": [
            {
                "id": ln.id,
                "centerline": ln.centerline.reshape(-1),
                "is_intersection": ln.is_intersection,
                "turn_direction": ln.turn_direction,
                "predecessors": list(ln.predecessors),
                "successors": list(ln.successors),
                "left_neighbor": ln.left_neighbor,
                "right_neighbor": ln.right_neighbor,
            }
            for ln in s.lanes
        ],
        "meta": _meta_json(s),
    }


def _meta_json(s: Scene) -> str:
    try:
        return json.dumps(s.meta, sort_keys=True)
    except (TypeError, ValueError) as e:  # a reader let a non-JSON value into the meta
        raise DatasetError(f"scene {s.scenario_id} (source {s.source}): its meta cannot be "
                           f"stored as JSON ({e})") from None


def _list_column(tb, name: str):
    """A list column of an Arrow table: (offsets ``[n + 1]``, flat values as numpy)."""
    col = tb.column(name).combine_chunks()
    return col.offsets.to_numpy(), col.values.to_numpy(zero_copy_only=False)


def _table_to_scenes(tb, where: str, rows: Sequence[int]) -> list[Scene]:
    """The scenes of the rows of an Arrow table of :func:`_features` (the same Scenes as
    :func:`row_to_scene` of each row); ``rows`` are their indices in the dataset at
    ``where``, which an error names with the scene."""
    n = tb.num_rows
    py = {k: tb.column(k).to_pylist() for k in ("scenario_id", "source", "dt", "n_past",
                                                 "n_agents", "n_steps", "focal", "track_ids",
                                                 "agent_types", "meta")}
    arrays = {k: _list_column(tb, k) for k in ("positions", "heading", "velocity", "valid")}
    lanes = tb.column("lanes").combine_chunks()
    lane_off = lanes.offsets.to_numpy()
    lf = dict(zip([f.name for f in lanes.type.value_type], lanes.values.flatten()))
    lane_py = {k: lf[k].to_pylist() for k in ("id", "is_intersection", "turn_direction",
                                              "predecessors", "successors", "left_neighbor",
                                              "right_neighbor")}
    cl = lf["centerline"]
    cl_off, cl_val = cl.offsets.to_numpy(), cl.values.to_numpy(zero_copy_only=False)
    out = []
    for r in range(n):
        try:
            out.append(_scene_of_row(r, py, arrays, lane_off, lane_py, cl_off, cl_val))
        except ValueError as e:  # a scene that breaks the contract, or a corrupt field
            at = f"{where}: row {rows[r]}, scene {py['scenario_id'][r]!r}: {e}"
            raise (SceneError(at) if isinstance(e, SceneError) else DatasetError(at)) from e
    return out


def _scene_of_row(r, py, arrays, lane_off, lane_py, cl_off, cl_val) -> Scene:
    """Row ``r`` of the columns :func:`_table_to_scenes` prepared."""
    a, t = int(py["n_agents"][r]), int(py["n_steps"][r])

    def arr(name, dtype, shape):
        o, v = arrays[name]
        return np.asarray(v[o[r]:o[r + 1]], dtype).reshape(shape)

    lo, hi = int(lane_off[r]), int(lane_off[r + 1])
    sl = slice(lo, hi)
    lanes_r = Lane.many(lane_py["id"][sl], cl_val, cl_off[lo:hi + 1],
                        lane_py["is_intersection"][sl], lane_py["turn_direction"][sl],
                        lane_py["predecessors"][sl], lane_py["successors"][sl],
                        lane_py["left_neighbor"][sl], lane_py["right_neighbor"][sl], typed=True)
    meta = py["meta"][r]
    return Scene(
        scenario_id=py["scenario_id"][r], source=py["source"][r], dt=py["dt"][r],
        n_past=py["n_past"][r], track_ids=tuple(py["track_ids"][r]),
        agent_types=tuple(py["agent_types"][r]),
        positions=arr("positions", np.float32, (a, t, 2)),
        heading=arr("heading", np.float32, (a, t)),
        velocity=arr("velocity", np.float32, (a, t, 2)),
        valid=arr("valid", bool, (a, t)), focal=py["focal"][r], lanes=tuple(lanes_r),
        meta=json.loads(meta) if meta else {})


def row_to_scene(r: dict[str, Any]) -> Scene:
    a, t = int(r["n_agents"]), int(r["n_steps"])
    lanes = tuple(
        Lane(
            id=ln["id"],
            centerline=np.asarray(ln["centerline"], np.float32).reshape(-1, 2),
            is_intersection=ln["is_intersection"],
            turn_direction=ln["turn_direction"],
            predecessors=tuple(ln["predecessors"]),
            successors=tuple(ln["successors"]),
            left_neighbor=ln["left_neighbor"],
            right_neighbor=ln["right_neighbor"],
        )
        for ln in r["lanes"]
    )
    return Scene(
        scenario_id=r["scenario_id"],
        source=r["source"],
        dt=r["dt"],
        n_past=r["n_past"],
        track_ids=tuple(r["track_ids"]),
        agent_types=tuple(r["agent_types"]),
        positions=np.asarray(r["positions"], np.float32).reshape(a, t, 2),
        heading=np.asarray(r["heading"], np.float32).reshape(a, t),
        velocity=np.asarray(r["velocity"], np.float32).reshape(a, t, 2),
        valid=np.asarray(r["valid"], bool).reshape(a, t),
        focal=r["focal"],
        lanes=lanes,
        meta=json.loads(r["meta"]) if r["meta"] else {},
    )


def combine_fingerprints(fps: Iterable[str]) -> str:
    h = hashlib.sha256()
    for fp in fps:
        h.update(fp.encode())
    return h.hexdigest()


def _prepare_out(out: Path, overwrite: bool) -> Path:
    out = Path(out)
    if out.exists() and not overwrite:
        raise DatasetError(f"{out} already exists (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))


def _commit(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp/final`` into ``out`` (replacing an old one) and clean up."""
    final = tmp / "final"
    if out.exists():
        old = tmp / "old"
        os.replace(out, old)
    os.replace(final, out)
    shutil.rmtree(tmp, ignore_errors=True)


def write_scenes(
    scenes: Iterable[Scene],
    out: str | os.PathLike,
    *,
    overwrite: bool = False,
    extra: dict[str, Any] | Callable[[], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Stream scenes into an Arrow dataset at ``out``, atomically. Returns the summary.

    Memory stays bounded: rows are written in batches as the iterator yields them.
    ``extra`` is merged into the summary file (e.g. the simulation settings); a callable is
    called once the iterator is exhausted (for statistics gathered while streaming).
    """
    from datasets import Dataset, disable_progress_bars

    disable_progress_bars()
    out = Path(out)
    tmp = _prepare_out(out, overwrite)
    fps: list[str] = []
    stats = {"agents": 0, "lanes": 0, "sources": set(), "dt": set(), "n_past": set(),
             "n_future": set()}

    def gen() -> Iterator[dict[str, Any]]:
        for s in scenes:
            fps.append(s.fingerprint())
            stats["agents"] += s.n_agents
            stats["lanes"] += len(s.lanes)
            stats["sources"].add(s.source)
            stats["dt"].add(round(s.dt, 6))
            stats["n_past"].add(s.n_past)
            stats["n_future"].add(s.n_future)
            yield scene_to_row(s)

    try:
        from datasets.arrow_writer import ArrowWriter

        raw = tmp / "raw.arrow"
        with ArrowWriter(features=_features(), path=str(raw), writer_batch_size=256) as w:
            for row in gen():
                w.write(row)
            w.finalize()
        if len(fps) == 0:
            raise DatasetError(f"{out}: no scenes to write")
        ds = Dataset.from_file(str(raw))
        ds.save_to_disk(str(tmp / "final"))
        del ds
        raw.unlink()
        summary = {
            "format_version": FORMAT_VERSION,
            "scenes": len(fps),
            "agents": stats["agents"],
            "lanes": stats["lanes"],
            "sources": sorted(stats["sources"]),
            "dt": _single(stats["dt"]),
            "n_past": _single(stats["n_past"]),
            "n_future": _single(stats["n_future"]),
            "fingerprint": combine_fingerprints(fps),
            "columns": [],
        }
        summary.update((extra() if callable(extra) else extra) or {})
        (tmp / "final" / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, sort_keys=True))
        _commit(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return summary


def _single(values: set) -> Any:
    vals = sorted(values)
    return vals[0] if len(vals) == 1 else vals


class SceneDataset(Sequence[Scene]):
    """A memory-mapped dataset of scenes; indexing returns :class:`Scene` objects.

    Extra columns (``descriptions``, ...) are available through :meth:`column` and
    :meth:`row`.
    """

    def __init__(self, path: str | os.PathLike):
        from datasets import load_from_disk

        self.path = Path(path)
        summary = self.path / SUMMARY_FILE
        if not summary.is_file():
            raise DatasetError(f"{self.path}: not an nlcap dataset (no {SUMMARY_FILE}); "
                               "make one with `nlcap simulate` or `nlcap convert`")
        try:
            self.summary: dict[str, Any] = json.loads(summary.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{summary}: corrupt summary ({e})") from e
        if self.summary.get("format_version") != FORMAT_VERSION:
            raise DatasetError(
                f"{self.path}: format version {self.summary.get('format_version')} but this "
                f"nlcap reads {FORMAT_VERSION}; rebuild the dataset")
        self.hf = load_from_disk(str(self.path))

    def __len__(self) -> int:
        return len(self.hf)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        i = int(i)
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"scene index {i} outside 0..{len(self) - 1} in {self.path}")
        return row_to_scene(self.hf[i])

    def __iter__(self) -> Iterator[Scene]:
        for k in range(0, len(self), 256):
            yield from self.scenes(range(k, min(len(self), k + 256)))

    def scenes(self, indices: Iterable[int]) -> list[Scene]:
        """The scenes at ``indices`` (in that order): the same Scenes as ``[self[i] for i in
        indices]``, decoded column by column from Arrow (numbers as array views, lanes built
        by :meth:`Lane.many`) instead of row by row through Python lists, several times
        faster (``bench/speed_dataset.py``: ``dataset_scenes_per_s``)."""
        idx = [int(i) + len(self) if int(i) < 0 else int(i) for i in indices]
        for i in idx:
            if not 0 <= i < len(self):
                raise IndexError(f"scene index {i} outside 0..{len(self) - 1} in {self.path}")
        if not idx:
            return []
        # the decoder makes tens of objects per lane and none of them forms a cycle
        with gc_paused():
            tb = self.hf.with_format("arrow")
            # a run of consecutive rows is a slice of the table (its few chunks, no gather)
            run = idx[-1] - idx[0] == len(idx) - 1 and all(
                b == a + 1 for a, b in zip(idx, idx[1:]))
            return _table_to_scenes(tb[idx[0]: idx[-1] + 1] if run else tb[idx], str(self.path),
                                    idx)

    def agent_slots(self, max_agents: int = 4) -> list[tuple[str, tuple[str, ...], list[int]]]:
        """For every scene, ``(scenario_id, track_ids, select_agents(scene, max_agents))``,
        read from the few columns the selection needs (no Scene is built, so nothing else is
        checked: a scene that breaks the contract is reported where it is read whole)."""
        tb = self.hf.with_format("arrow").select_columns(
            ["scenario_id", "track_ids", "n_past", "n_agents", "n_steps", "focal", "positions",
             "valid"])
        out = []
        for k in range(0, len(self), 4096):
            part = tb[k: k + 4096]
            py = {c: part.column(c).to_pylist() for c in ("scenario_id", "track_ids", "n_past",
                                                          "n_agents", "n_steps", "focal")}
            (po, pv), (vo, vv) = _list_column(part, "positions"), _list_column(part, "valid")
            for r in range(part.num_rows):
                a, t, t0 = py["n_agents"][r], py["n_steps"][r], py["n_past"][r] - 1
                pos = np.asarray(pv[po[r]:po[r + 1]], np.float32).reshape(a, t, 2)[:, t0]
                val = np.asarray(vv[vo[r]:vo[r + 1]], bool).reshape(a, t)[:, t0]
                out.append((py["scenario_id"][r], tuple(py["track_ids"][r]),
                            _select(py["focal"][r], val, pos, max_agents)))
        return out

    def row(self, i: int) -> dict[str, Any]:
        return self.hf[int(i)]

    def column(self, name: str) -> list[Any]:
        """The whole column as a Python list, converted from Arrow at once (``self.hf[name]``
        is a lazy column whose every element costs a row lookup)."""
        if name not in self.hf.column_names:
            raise DatasetError(f"{self.path}: no column {name!r} (have {self.hf.column_names})")
        return self.hf.with_format("arrow")[name].to_pylist()

    @property
    def columns(self) -> list[str]:
        return list(self.hf.column_names)

    def index_of(self, scenario_id: str) -> int:
        ids = self.column("scenario_id")
        try:
            return ids.index(scenario_id)
        except ValueError:
            raise DatasetError(f"{self.path}: no scene with id {scenario_id!r}") from None

    def info(self) -> dict[str, Any]:
        keys = ("scenes", "agents", "dt", "n_past", "n_future", "lanes", "sources", "fingerprint")
        return {k: self.summary[k] for k in keys}

    def verify(self) -> str:
        """Recompute the content fingerprint and compare it with the stored one."""
        fp = combine_fingerprints(s.fingerprint() for s in self)
        if fp != self.summary["fingerprint"]:
            raise DatasetError(f"{self.path}: fingerprint mismatch (stored "
                               f"{self.summary['fingerprint'][:12]}, recomputed {fp[:12]})")
        return fp


def load_scenes(path: str | os.PathLike) -> SceneDataset:
    return SceneDataset(path)


def _json_default(o: Any) -> Any:
    return o.tolist() if hasattr(o, "tolist") else repr(o)


def add_columns(path: str | os.PathLike, columns: dict[str, list[Any]],
                summary_update: dict[str, Any] | None = None, features: dict | None = None) -> None:
    """Add (or replace) columns of a dataset in place, atomically (write beside, rename)."""
    from datasets import disable_progress_bars

    disable_progress_bars()
    path = Path(path)
    ds = SceneDataset(path)
    hf = ds.hf
    for name, values in columns.items():
        if len(values) != len(hf):
            raise DatasetError(f"{path}: column {name!r} has {len(values)} values for "
                               f"{len(hf)} scenes")
        if name in hf.column_names:
            hf = hf.remove_columns(name)
        feat = None if features is None else features.get(name)
        # the new fingerprint from the values' JSON (datasets would otherwise hash the column
        # by pickling it with dill: 0.57 s for the 26,000-scene descriptions, against 0.03)
        fp = hashlib.sha256(json.dumps([getattr(hf, "_fingerprint", ""), name, values],
                                       default=_json_default).encode()).hexdigest()[:32]
        hf = hf.add_column(name, values, feature=feat, new_fingerprint=fp)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        hf.save_to_disk(str(tmp / "final"))
        summary = dict(ds.summary)
        summary["columns"] = sorted(set(summary.get("columns", [])) | set(columns))
        summary.update(summary_update or {})
        (tmp / "final" / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, sort_keys=True))
        del hf, ds
        _commit(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ---------------------------------------------------------------------------- batching
def select_agents(scene: Scene, max_agents: int = 4) -> list[int]:
    """The agents a model sees: the focal agent first, then the others valid at t = 0,
    nearest first (ties by index). Agent tokens ``Agent#k`` refer to slot k (1-based) here.
    """
    t0 = scene.n_past - 1
    return _select(scene.focal, scene.valid[:, t0], scene.positions[:, t0], max_agents)


def _select(f: int, valid_t0: np.ndarray, pos_t0: np.ndarray, max_agents: int) -> list[int]:
    """:func:`select_agents` from the focal index, who is valid at t = 0 ``[A]`` and the
    positions then ``[A, 2]`` (float32, as a Scene holds them)."""
    others = [i for i in range(len(valid_t0)) if i != f and valid_t0[i]]
    d = np.linalg.norm(pos_t0[others] - pos_t0[f], axis=-1) if others else np.zeros(0)
    order = [others[k] for k in np.argsort(d, kind="stable")]
    return [f] + order[: max_agents - 1]


def resample_polylines(polylines: Sequence[np.ndarray], n: int) -> np.ndarray:
    """:func:`resample_polyline` of each ``[P_k, 2]`` polyline (P_k >= 2, as lanes have)
    at once: ``[K, n, 2]``, the
    same numbers to the last bit (the arc lengths summed along each polyline in its own
    order, ``np.linspace``'s steps, and ``np.interp``'s segment choice, formula and
    fallbacks, written out over a padded ``[K, P_max]`` layout)."""
    k = len(polylines)
    counts = np.array([len(p) for p in polylines])
    pm = int(counts.max())
    pts = np.zeros((k, pm, 2), np.float64)
    for i, p in enumerate(polylines):
        pts[i, : len(p)] = p
    inside = np.arange(pm)[None, :] < counts[:, None]  # [K, P_max]
    d = np.diff(pts, axis=1)
    seg = np.sqrt((d * d).sum(-1))  # = np.linalg.norm(..., axis=-1)
    seg = np.where(inside[:, 1:], seg, 0.0)
    s = np.concatenate([np.zeros((k, 1)), np.cumsum(seg, axis=1)], axis=1)  # [K, P_max]
    end = s[np.arange(k), counts - 1]
    out = np.repeat(pts[:, :1], n, axis=1)  # zero-length polylines: the first point
    ok = end > 0
    if not ok.any():
        return out
    s, pts, counts, end = s[ok], pts[ok], counts[ok], end[ok]
    q = np.linspace(0.0, end, n).T  # [K', n]: the same numbers as one linspace per row
    # np.interp: the segment j with s[j] <= q < s[j + 1] (counted, so repeats are skipped)
    xp = np.where(inside[ok], s, np.inf)
    j = (xp[:, None, :] <= q[:, :, None]).sum(-1) - 1  # [K', n]
    last = counts[:, None] - 1
    jj = np.clip(j, 0, last - 1)
    rows = np.arange(len(s))[:, None]
    x0, x1 = xp[rows, jj], xp[rows, jj + 1]
    res = np.empty(q.shape + (2,))
    for c in range(2):
        f0, f1 = pts[rows, jj, c], pts[rows, jj + 1, c]
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = (f1 - f0) / (x1 - x0)
            r = slope * (q - x0) + f0
            r = np.where(np.isnan(r), slope * (q - x1) + f1, r)
        r = np.where(np.isnan(r) & (f0 == f1), f0, r)
        r = np.where(q == x0, f0, r)  # an exact knot
        f_first, f_last = pts[rows[:, 0], 0, c][:, None], pts[rows, last, c]
        r = np.where((j >= last) | (q > end[:, None]), f_last, r)
        res[..., c] = np.where(q < 0.0, f_first, r)
    out[ok] = res
    return out


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points equally spaced by arc length along a ``[P, 2]`` polyline."""
    p = np.asarray(points, np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], -1)


@dataclass
class BatchConfig:
    max_agents: int = 4
    max_lanes: int = 32
    lane_points: int = 10
    lane_radius: float = 60.0  # metres around the focal agent at t = 0


@dataclass
class Batch:
    """Padded tensors in each scene's focal frame (see :meth:`Scene.frame`).

    Shapes: B scenes, A agent slots, Tp past / Tf future steps, L lanes, P points per lane.

    past [B, A, Tp, 2], past_valid [B, A, Tp], future [B, A, Tf, 2], future_valid [B, A, Tf],
    agent_mask [B, A] (slot holds an agent valid at t = 0), agent_type [B, A] (index into
    AGENT_TYPES), lanes [B, L, P, 2], lane_mask [B, L], lane_attr [B, L, 4]
    (is_intersection, turn left, turn right, straight), origin [B, 2] and yaw [B] (float64,
    the frame), agent_index [B, A] (index into the scene's agents, -1 for padding),
    tokens [B, A, M] (long, optional) and has_tokens [B, A].
    """

    past: Any
    past_valid: Any
    future: Any
    future_valid: Any
    agent_mask: Any
    agent_type: Any
    lanes: Any
    lane_mask: Any
    lane_attr: Any
    origin: Any
    yaw: Any
    agent_index: Any
    tokens: Any = None
    has_tokens: Any = None

    def to(self, device: Any) -> "Batch":
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to(device) if hasattr(v, "to") else v
        return Batch(**out)

    @property
    def size(self) -> int:
        return int(self.past.shape[0])


def scene_arrays(scene: Scene, cfg: BatchConfig) -> dict[str, np.ndarray]:
    """The per-scene numpy arrays that :func:`collate` stacks."""
    out, polys = _scene_arrays(scene, cfg)
    if polys:
        out["lanes"][: len(polys)] = resample_polylines(polys, cfg.lane_points)
    return out


def _resample_many(polys: list[np.ndarray], n: int) -> np.ndarray:
    """:func:`resample_polylines` of many polylines (several scenes' lanes), the same rows:
    polylines of similar point counts go together (each group is padded to its longest,
    so one long lane does not widen them all)."""
    counts = np.fromiter(map(len, polys), np.int64, len(polys))
    out = np.empty((len(polys), n, 2), np.float64)
    group = np.ceil(np.log2(counts)).astype(np.int64)
    for g in np.unique(group):
        rows = np.nonzero(group == g)[0]
        out[rows] = resample_polylines([polys[r] for r in rows], n)
    return out


def _scene_arrays(scene: Scene, cfg: BatchConfig) -> tuple[dict[str, np.ndarray], list]:
    """:func:`scene_arrays` before the lanes are resampled: the arrays (``lanes`` still
    zero) and the kept centerlines in the focal frame, in slot order."""
    sel = select_agents(scene, cfg.max_agents)
    origin, yaw = scene.frame()
    a, tp = cfg.max_agents, scene.n_past
    pos = np.zeros((a, scene.n_steps, 2), np.float32)
    val = np.zeros((a, scene.n_steps), bool)
    pos[: len(sel)] = to_frame(scene.positions[sel], origin, yaw)
    val[: len(sel)] = scene.valid[sel]
    pos[~val] = 0.0
    types = np.zeros(a, np.int64)
    types[: len(sel)] = [AGENT_TYPES.index(scene.agent_types[i]) for i in sel]
    idx = np.full(a, -1, np.int64)
    idx[: len(sel)] = sel
    mask = np.zeros(a, bool)
    mask[: len(sel)] = val[: len(sel), tp - 1]

    lanes = np.zeros((cfg.max_lanes, cfg.lane_points, 2), np.float32)
    lmask = np.zeros(cfg.max_lanes, bool)
    lattr = np.zeros((cfg.max_lanes, 4), np.float32)
    polys: list[np.ndarray] = []
    if scene.lanes:
        # every centerline in the focal frame at once; a lane's distance is its nearest point
        counts = np.array([len(ln.centerline) for ln in scene.lanes])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        local = to_frame(np.concatenate([ln.centerline for ln in scene.lanes]), origin, yaw)
        dist = np.minimum.reduceat(np.linalg.norm(local, axis=-1), starts)
        order = [k for k in np.argsort(dist, kind="stable") if dist[k] <= cfg.lane_radius]
        order = order[: cfg.max_lanes]
        polys = [local[starts[k]: starts[k] + counts[k]] for k in order]
        for j, k in enumerate(order):
            ln = scene.lanes[k]
            lmask[j] = True
            lattr[j] = (ln.is_intersection, ln.turn_direction == "left",
                        ln.turn_direction == "right", ln.turn_direction == "straight")
    return {
        "past": pos[:, :tp], "past_valid": val[:, :tp],
        "future": pos[:, tp:], "future_valid": val[:, tp:],
        "agent_mask": mask, "agent_type": types, "lanes": lanes, "lane_mask": lmask,
        "lane_attr": lattr, "origin": np.asarray(origin, np.float64),
        "yaw": np.float64(yaw), "agent_index": idx,
    }, polys


def collate(scenes: Sequence[Scene], cfg: BatchConfig | None = None,
            tokens: Sequence[np.ndarray | None] | None = None) -> Batch:
    """Stack scenes (same n_past / n_future) into a padded :class:`Batch` of torch tensors.

    ``tokens``: optional per-scene ``[A_scene_selected, M]`` id arrays (already in slot
    order, as the annotators store them), or None for a scene without descriptions.
    """
    import torch

    cfg = cfg or BatchConfig()
    if not scenes:
        raise ValueError("collate: empty list of scenes")
    shapes = {(s.n_past, s.n_future) for s in scenes}
    if len(shapes) != 1:
        raise ValueError(f"collate: scenes have different (n_past, n_future): {sorted(shapes)}")
    pairs = [_scene_arrays(s, cfg) for s in scenes]
    # every scene's kept lanes resampled together (the same rows: resampling is per row)
    polys = [p for _, ps in pairs for p in ps]
    if polys:
        res = _resample_many(polys, cfg.lane_points)
        k = 0
        for arrays, ps in pairs:
            arrays["lanes"][: len(ps)] = res[k: k + len(ps)]
            k += len(ps)
    parts = [arrays for arrays, _ in pairs]
    out = {k: torch.from_numpy(np.stack([p[k] for p in parts])) for k in parts[0]}
    if tokens is not None:
        m = max((t.shape[1] for t in tokens if t is not None), default=1)
        tok = np.zeros((len(scenes), cfg.max_agents, m), np.int64)
        has = np.zeros((len(scenes), cfg.max_agents), bool)
        for b, t in enumerate(tokens):
            if t is None:
                continue
            t = np.asarray(t, np.int64)[: cfg.max_agents]
            tok[b, : t.shape[0], : t.shape[1]] = t
            has[b, : t.shape[0]] = (t != 0).any(axis=1)
        out["tokens"] = torch.from_numpy(tok)
        out["has_tokens"] = torch.from_numpy(has)
    return Batch(**out)


def iter_batches(ds: SceneDataset | Sequence[Scene], batch_size: int, cfg: BatchConfig | None = None,
                 indices: Sequence[int] | None = None,
                 tokens_fn: Callable[[int], np.ndarray | None] | None = None) -> Iterator[Batch]:
    idx = list(range(len(ds))) if indices is None else list(indices)
    for k in range(0, len(idx), batch_size):
        chunk = idx[k: k + batch_size]
        scenes = ds.scenes(chunk) if isinstance(ds, SceneDataset) else [ds[i] for i in chunk]
        toks = None if tokens_fn is None else [tokens_fn(i) for i in chunk]
        yield collate(scenes, cfg, toks)
