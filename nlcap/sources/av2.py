"""Argoverse 2 motion forecasting: ``scenario_<id>.parquet`` + ``log_map_archive_<id>.json``.

The parquet has one row per (track, timestep) where the track was observed:
``track_id, object_type, object_category, timestep (0..109), position_x, position_y,
heading, velocity_x, velocity_y, scenario_id, num_timestamps, focal_track_id, city``.
110 steps at 10 Hz: 50 observed, 60 future. The dataset's own heading and velocity are
used. Focal: ``focal_track_id`` (object_category 3); the scored tracks (category 2) follow it
as focal candidates.

Agent types: vehicle, bus, pedestrian, cyclist as such; motorcyclist -> motorcycle;
static, background, construction, riderless_bicycle and unknown -> unknown. Any other value
is bad input.

Numeric columns are cast to float64 / int64 (a value that does not cast, e.g. a string
column holding "abc" or a timestep of 3.5, is bad input naming the column and row).

Lanes come from the scenario's own static map JSON beside the parquet,
``log_map_archive_<scenario_id>.json`` (``lane_segments``: centerline, is_intersection,
predecessors, successors, left / right neighbour ids). AV2 gives no turn direction: it is
computed from the geometry of intersection lanes (``none`` elsewhere). Lane segments with
fewer than 2 centerline points are left out and counted in ``meta["lanes_too_short"]``. A
scenario with no map JSON beside it gets no lanes, and the summary counts it; a scenario
whose own map is missing while other ``log_map_archive_*.json`` files are beside it is bad
input (in the AV2 layout every map belongs to the scenario of the same id: another one's
map would give wrong lanes).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ..scene import Lane
from .common import BadInput, ItemResult, Log, Reader, Window, check_finite, find_files, \
    item_name, log_result, turn_from_centerline

REQUIRED = ("track_id", "object_type", "object_category", "timestep", "position_x",
            "position_y", "heading", "velocity_x", "velocity_y", "scenario_id",
            "focal_track_id")
OBJECT_TYPES = {
    "vehicle": "vehicle", "bus": "bus", "pedestrian": "pedestrian", "cyclist": "cyclist",
    "motorcyclist": "motorcycle", "static": "unknown", "background": "unknown",
    "construction": "unknown", "riderless_bicycle": "unknown", "unknown": "unknown",
}
N_PAST = 50
DT = 0.1
NO_MAP = "no static map JSON beside the scenario: no lanes"


def _arr(tb, name: str, path: Path) -> np.ndarray:
    col = tb.column(name)
    if col.null_count:
        k = int(np.argmax(col.is_null().to_numpy(zero_copy_only=False)))
        raise BadInput(path, f"{name} is null", f"row {k}")
    return col.to_numpy(zero_copy_only=False)


def _num(tb, name: str, path: Path, integer: bool = False) -> np.ndarray:
    """Column ``name`` as float64 (``integer``: int64), cast by pyarrow (safe casts only: a
    string that is no number, or 3.5 for an integer, is :class:`BadInput` naming the row)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    col = tb.column(name)
    if col.null_count:
        _arr(tb, name, path)
    typ = pa.int64() if integer else pa.float64()
    if col.type != typ:
        what = "an integer" if integer else "a number"
        try:
            col = pc.cast(col, typ)
        except pa.ArrowInvalid:
            arr = col.combine_chunks()
            lo, hi = 0, len(arr)  # the prefix arr[:lo] casts, arr[:hi] does not
            while hi - lo > 1:
                mid = (lo + hi) // 2
                try:
                    pc.cast(arr.slice(0, mid), typ)
                    lo = mid
                except pa.ArrowInvalid:
                    hi = mid
            k = hi - 1
            raise BadInput(path, f"{name} is not {what}: {arr[k].as_py()!r}",
                           f"row {k}") from None
        except (pa.ArrowNotImplementedError, pa.ArrowTypeError):
            raise BadInput(path, f"{name} has type {col.type}, not {what}") from None
    return col.to_numpy()


def _codes(tb, name: str, path: Path) -> tuple[np.ndarray, list[str]]:
    col = tb.column(name)
    if col.null_count:
        _arr(tb, name, path)
    enc = col.combine_chunks().cast("string").dictionary_encode()
    return (enc.indices.to_numpy(zero_copy_only=False).astype(np.int64),
            [str(x) for x in enc.dictionary.to_pylist()])


def map_lanes(path: Path) -> tuple[tuple[Lane, ...], int]:
    """The lanes of a map JSON, and the number of lane segments left out for having fewer
    than 2 centerline points."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadInput(path, f"unreadable map JSON ({e})") from None
    segs = doc.get("lane_segments") if isinstance(doc, dict) else None
    if not isinstance(segs, dict):
        raise BadInput(path, "no lane_segments object in the map JSON")
    lanes = []
    short = 0
    for key, seg in segs.items():
        where = f"lane segment {key}"
        try:
            pts = np.array([[p["x"], p["y"]] for p in seg["centerline"]], np.float64)
        except (KeyError, TypeError) as e:
            raise BadInput(path, f"centerline without x/y ({e})", where) from None
        except ValueError as e:
            raise BadInput(path, f"centerline x/y is not a number ({e})", where) from None
        if len(pts) < 2:
            short += 1
            continue
        if not np.isfinite(pts).all():
            raise BadInput(path, "non-finite centerline point", where)
        links = {}
        for k in ("predecessors", "successors"):
            v = seg.get(k)
            if v is not None and not isinstance(v, list):
                raise BadInput(path, f"{k} is a {type(v).__name__} ({v!r}), not a list of "
                                     "lane ids", where)
            links[k] = tuple(_lane_id(path, x, where, k) for x in v or ())
        inter = seg.get("is_intersection", False)
        if not isinstance(inter, bool):  # a JSON string "false" is not false
            raise BadInput(path, f"is_intersection is {inter!r}, not a JSON true / false",
                           where)

        lanes.append(Lane(
            id=str(seg.get("id", key)), centerline=pts.astype(np.float32), is_intersection=inter,
            turn_direction=turn_from_centerline(pts) if inter else "none",
            predecessors=links["predecessors"], successors=links["successors"],
            left_neighbor=_lane_id(path, seg.get("left_neighbor_id"), where,
                                   "left_neighbor_id", none_ok=True),
            right_neighbor=_lane_id(path, seg.get("right_neighbor_id"), where,
                                    "right_neighbor_id", none_ok=True),
        ))
    return tuple(lanes), short


def _lane_id(path: Path, v: Any, where: str, key: str, none_ok: bool = False) -> str | None:
    """A lane id of the map JSON (an integer, or a string) as the Lane's string id; null only
    where the schema allows it (a missing neighbour). Anything else is bad input: as a
    string ("None", "{'x': 1}") it would link to a lane that does not exist."""
    if v is None and none_ok:
        return None
    if isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool)):
        return str(v)
    raise BadInput(path, f"{key} holds {v!r}, not a lane id (an integer or a string)", where)


def find_map(parquet: Path, scenario_id: str) -> Path | None:
    """The scenario's own ``log_map_archive_<id>.json`` beside the parquet; ``None`` when
    the folder holds no map JSON at all; :class:`BadInput` when it holds only other
    scenarios' maps (never use another scenario's map)."""
    exact = parquet.parent / f"log_map_archive_{scenario_id}.json"
    if exact.is_file():
        return exact
    maps = sorted(p.name for p in parquet.parent.glob("log_map_archive_*.json"))
    if maps:
        listed = ", ".join(maps[:3]) + (f" and {len(maps) - 3} more" if len(maps) > 3 else "")
        raise BadInput(parquet, f"scenario {scenario_id} has no map {exact.name} beside it; "
                                f"the folder has only other scenarios' maps: {listed}")
    return None


def scenario_log(path: Path, notes: list[str]) -> Log:
    import pyarrow as pa
    import pyarrow.parquet as pq

    if path.stat().st_size == 0:
        raise BadInput(path, "empty file")
    try:
        tb = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise BadInput(path, f"unreadable parquet ({e})") from None
    missing = [c for c in REQUIRED if c not in tb.column_names]
    if missing:
        raise BadInput(path, f"missing column(s) {', '.join(missing)}")
    if tb.num_rows == 0:
        raise BadInput(path, "no rows")
    inv, ids = _codes(tb, "track_id", path)
    if "" in ids:
        raise BadInput(path, "track_id is empty", f"row {int(np.argmax(inv == ids.index('')))}")
    tinv, tnames = _codes(tb, "object_type", path)
    for k, name in enumerate(tnames):
        if name not in OBJECT_TYPES:
            r = int(np.argmax(tinv == k))
            raise BadInput(path, f"unknown object_type {name!r}", f"row {r}")
    step = _num(tb, "timestep", path, integer=True)
    cat = _num(tb, "object_category", path, integer=True)
    xy = np.stack([_num(tb, "position_x", path), _num(tb, "position_y", path)], 1)
    hd = _num(tb, "heading", path)
    vel = np.stack([_num(tb, "velocity_x", path), _num(tb, "velocity_y", path)], 1)
    for name, a in (("position", xy), ("heading", hd), ("velocity", vel)):
        check_finite(str(path), a, lambda k: f"row {k}", name)
    if "num_timestamps" in tb.column_names:
        T = int(_num(tb, "num_timestamps", path, integer=True)[0])
    else:
        T = int(step.max()) + 1
    bad = (step < 0) | (step >= T)
    if bad.any():
        r = int(np.argmax(bad))
        raise BadInput(path, f"timestep {step[r]} outside 0..{T - 1}", f"row {r}")
    A = len(ids)
    key = inv * T + step
    uk, first = np.unique(key, return_index=True)
    if len(uk) < len(key):
        r = int(np.setdiff1d(np.arange(len(key)), first).min())
        raise BadInput(path, f"second row for track {ids[inv[r]]} at timestep {step[r]}",
                       f"row {r}")
    track_type = np.full(A, -1)
    track_type[inv] = tinv
    if (track_type[inv] != tinv).any():
        r = int(np.argmax(track_type[inv] != tinv))
        raise BadInput(path, f"track {ids[inv[r]]} changes object_type", f"row {r}")
    track_cat = np.zeros(A, np.int64)
    np.maximum.at(track_cat, inv, cat)
    pos = np.zeros((A, T, 2))
    heading = np.zeros((A, T))
    velocity = np.zeros((A, T, 2))
    valid = np.zeros((A, T), bool)
    pos[inv, step] = xy
    heading[inv, step] = hd
    velocity[inv, step] = vel
    valid[inv, step] = True
    sid = str(_arr(tb, "scenario_id", path)[0])
    focal_id = str(_arr(tb, "focal_track_id", path)[0])
    if focal_id not in ids:
        raise BadInput(path, f"focal_track_id {focal_id} has no rows")
    focal = ids.index(focal_id)
    cands = [focal] + [int(k) for k in np.flatnonzero(track_cat == 2) if k != focal]
    mp = find_map(path, sid)
    short = 0
    if mp is None:
        lanes: tuple[Lane, ...] = ()
        notes.append(NO_MAP)
    else:
        lanes, short = map_lanes(mp)
    city = str(_arr(tb, "city", path)[0]) if "city" in tb.column_names else None
    meta = {"city": city, "file": path.name, "focal_track_id": focal_id,
            "scored_track_ids": [ids[k] for k in np.flatnonzero(track_cat == 2)],
            "map_file": mp.name if mp else None}
    if short:
        meta["lanes_too_short"] = short
    return Log(
        scenario_id=sid, source="argoverse2", dt=DT, n_past=N_PAST, track_ids=ids,
        agent_types=[OBJECT_TYPES[tnames[t]] for t in track_type], positions=pos,
        valid=valid, heading=heading, velocity=velocity, candidates=cands, lanes=lanes,
        meta=meta,
    )


class AV2Reader(Reader):
    name = "argoverse2"
    title = "Argoverse 2 motion forecasting (scenario parquet + static map JSON)"
    item_kind = "scenario"

    def units(self, path: Path, options: dict[str, Any]) -> list[Any]:
        root = Path(path)
        files = find_files(root, ["scenario_*.parquet", "*.parquet"], "scenario parquet files")
        base = root if root.is_dir() else root.parent
        return [(str(f), item_name(f, base)) for f in files]

    def read_unit(self, unit: Any, window: Window, options: dict[str, Any]) -> list[ItemResult]:
        file, name = unit
        notes: list[str] = []
        r = log_result(name, lambda: scenario_log(Path(file), notes), window)
        r.notes.extend(notes)
        return [r]


READER = AV2Reader()
