"""Argoverse 1.1 motion forecasting: one CSV per sequence (a folder of them, or one file).

Columns ``TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME``; ``OBJECT_TYPE`` is ``AV``,
``AGENT`` or ``OTHERS``. A sequence has 50 timestamps at about 10 Hz (20 in the test split):
the first 20 are observed, the last 30 are the future. The AGENT track is the focal agent.

* Steps are the sequence's distinct timestamps, in order. The sweeps are not exactly 0.1 s
  apart, so velocities use the true time differences (causally: backward differences, never
  reading the future at t = 0); headings come from the same displacements.
* A sequence whose median step is more than ``step_tolerance`` (default 0.1, i.e. 10 %;
  ``--step-tolerance``) off 0.1 s is bad input naming the measured step and span: its
  scene would say dt = 0.1 s while 50 steps span, say, 13 s, so speed words, horizons and
  minADE at "3 s" would all be wrong (6 of the 20 public sample sequences of
  argoverse-api step 0.118-0.281 s). ``--step-tolerance inf`` keeps them, at dt = 0.1 s.
* Every row needs a TRACK_ID, an OBJECT_TYPE and a CITY_NAME, and the city is one per file:
  an empty one, or a second city, is bad input naming the line.
* Agent types: the CSVs give no class. AGENT and AV are vehicles (the forecasting focal
  tracks are vehicles; AV is the ego car); OTHERS are ``unknown``.
* Track order: AGENT, AV, then OTHERS in order of first appearance.
* Maps are optional (the public map files are not shipped with the sequences). With
  ``map=PATH`` (``--map`` on the command line: an Argoverse ``*_vector_map.xml`` file, or a
  folder of them, one per city, ``PIT`` / ``MIA`` in the name) each scene gets the lane
  centerlines that pass within ``map_radius`` metres (default 80) of the focal agent
  at its own t = 0 (each window's, with ``--past`` / ``--stride``): never chosen by the
  future path. ``turn_direction`` LEFT / RIGHT map to left /
  right, NONE to straight inside an intersection and none elsewhere. Without a map the
  scenes have no lanes, and the summary says so.
* Bad input is reported with the file's own line numbers (blank lines, which pyarrow skips,
  are counted); a file that is not UTF-8 text is bad input naming the line.
"""

from __future__ import annotations

import csv
import functools
import io
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np

from ..scene import Lane
from .common import BadInput, ItemResult, Log, Reader, Window, find_files, item_name, \
    log_result

COLUMNS = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME")
OBJECT_TYPES = {"AGENT": "vehicle", "AV": "vehicle", "OTHERS": "unknown"}
_ORDER = {"AGENT": 0, "AV": 1, "OTHERS": 2}
N_PAST = 20
DT = 0.1
CITIES = ("PIT", "MIA")
STEP_TOLERANCE = 0.1  # of DT: a median step off by more is bad input


def _line_count(data: bytes) -> int:
    """Line breaks in ``data`` (``\n``, ``\r\n`` or ``\r``, as pyarrow reads them)."""
    return data.count(b"\n") + data.count(b"\r") - data.count(b"\r\n")


def _locate_csv_problem(path: Path) -> tuple[int, str]:
    """Line number (1-based) and description of the first row pyarrow refused."""
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        return _line_count(data[:e.start]) + 1, f"not UTF-8 text (byte 0x{data[e.start]:02x})"
    rows = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next((r for r in rows if r), None)  # pyarrow skips empty lines
        if header is None:
            return 1, "empty file"
        n = len(header)
        idx = {c: k for k, c in enumerate(header)}
        for row in rows:
            if not row:
                continue
            line = rows.line_num
            if len(row) != n:
                return line, f"expected {n} columns, got {len(row)}"
            for c in ("TIMESTAMP", "X", "Y"):
                if c in idx:
                    try:
                        float(row[idx[c]])
                    except ValueError:
                        return line, f"{c} is not a number: {row[idx[c]]!r}"
    except csv.Error as e:
        return rows.line_num, f"unreadable CSV ({e})"
    return 0, ""


def _line(path: Path, row: int) -> str:
    """``line N``: the file line of data row ``row`` (0-based, as pyarrow numbers rows,
    after skipping empty lines)."""
    k = -1  # non-empty lines seen, the header being the first
    for n, text in enumerate(path.read_bytes().splitlines(), start=1):
        if text:
            k += 1
            if k == row + 1:
                return f"line {n}"
    return f"row {row + 1}"


def _read_table(path: Path):
    import pyarrow as pa
    import pyarrow.csv as pcsv

    if path.stat().st_size == 0:
        raise BadInput(path, "empty file")
    types = {"TIMESTAMP": pa.float64(), "X": pa.float64(), "Y": pa.float64(),
             "TRACK_ID": pa.string(), "OBJECT_TYPE": pa.string(), "CITY_NAME": pa.string()}
    try:
        return pcsv.read_csv(path, read_options=pcsv.ReadOptions(use_threads=False),
                             convert_options=pcsv.ConvertOptions(column_types=types))
    except (pa.ArrowInvalid, UnicodeDecodeError) as e:
        line, what = _locate_csv_problem(path)
        if line:
            raise BadInput(path, what, f"line {line}") from None
        raise BadInput(path, f"unreadable CSV ({e})") from None


def _column(tb, name: str, path: Path) -> np.ndarray:
    col = tb.column(name)
    if col.null_count:
        k = int(np.argmax(col.is_null().to_numpy(zero_copy_only=False)))
        raise BadInput(path, f"{name} is empty or NaN", _line(path, k))
    return col.to_numpy(zero_copy_only=False)


def _codes(tb, name: str, path: Path) -> tuple[np.ndarray, list[str]]:
    col = tb.column(name)
    if col.null_count:
        _column(tb, name, path)
    enc = col.combine_chunks().dictionary_encode() if col.num_chunks != 1 else \
        col.chunk(0).dictionary_encode()
    return enc.indices.to_numpy(zero_copy_only=False).astype(np.int64), \
        [str(x) for x in enc.dictionary.to_pylist()]


def sequence_log(path: Path, options: dict[str, Any]) -> Log:
    tb = _read_table(path)
    missing = [c for c in COLUMNS if c not in tb.column_names]
    if missing:
        raise BadInput(path, f"missing column(s) {', '.join(missing)} "
                             f"(have {', '.join(tb.column_names)})")
    if tb.num_rows == 0:
        raise BadInput(path, "no data rows")
    ts = _column(tb, "TIMESTAMP", path).astype(np.float64)
    # dictionary codes follow first appearance: no string sorting
    tid_codes, ids = _codes(tb, "TRACK_ID", path)
    kind_inv, kinds = _codes(tb, "OBJECT_TYPE", path)
    xy = np.stack([_column(tb, "X", path), _column(tb, "Y", path)], axis=1).astype(np.float64)
    city_inv, cities = _codes(tb, "CITY_NAME", path)
    for name, codes, names in (("TRACK_ID", tid_codes, ids), ("OBJECT_TYPE", kind_inv, kinds),
                               ("CITY_NAME", city_inv, cities)):
        if "" in names:
            row = int(np.argmax(codes == names.index("")))
            raise BadInput(path, f"{name} is empty", _line(path, row))
    if len(cities) > 1:
        row = int(np.argmax(city_inv != 0))
        raise BadInput(path, f"CITY_NAME {cities[city_inv[row]]!r} after {cities[0]!r}: one "
                             "sequence is in one city", _line(path, row))
    city = cities[0]
    if not np.isfinite(ts).all():
        k = int(np.argmax(~np.isfinite(ts)))
        raise BadInput(path, f"TIMESTAMP is not finite ({ts[k]})", _line(path, k))
    fin = np.isfinite(xy).all(axis=1)
    if not fin.all():
        k = int(np.argmax(~fin))
        raise BadInput(path, f"X/Y not finite ({xy[k].tolist()})", _line(path, k))
    for k, name in enumerate(kinds):
        if name not in OBJECT_TYPES:
            row = int(np.argmax(kind_inv == k))
            raise BadInput(path, f"unknown OBJECT_TYPE {name!r} (expected AV, AGENT or "
                                 "OTHERS)", _line(path, row))
    times, t_inv = np.unique(ts, return_inverse=True)
    tol = float(options.get("step_tolerance", STEP_TOLERANCE))
    if len(times) >= 2:
        step = float(np.median(np.diff(times)))
        if not abs(step - DT) <= tol * DT:
            raise BadInput(path, f"timestamps {step:.3f} s apart (median), not Argoverse 1's "
                                 f"{DT} s: its {len(times)} steps span "
                                 f"{times[-1] - times[0]:.1f} s (--step-tolerance, now "
                                 f"{tol:g}, is how far off {DT} s a step may be)")
    inv = tid_codes
    A = len(ids)
    first = np.arange(A)  # codes are in order of first appearance
    T = len(times)
    key = inv.astype(np.int64) * T + t_inv
    ukey, kfirst, kcount = np.unique(key, return_index=True, return_counts=True)
    if len(ukey) < len(key):
        dup_rows = np.setdiff1d(np.arange(len(key)), kfirst)
        r = int(dup_rows.min())
        raise BadInput(path, f"second row for track {ids[inv[r]]} at TIMESTAMP "
                             f"{float(ts[r])!r}", _line(path, r))
    rank = np.array([_ORDER[str(k)] for k in kinds])[kind_inv]
    track_rank = np.full(A, 9)
    np.minimum.at(track_rank, inv, rank)
    mixed = rank != track_rank[inv]
    if mixed.any():
        r = int(np.argmax(mixed))
        raise BadInput(path, f"track {ids[inv[r]]} changes OBJECT_TYPE to {kinds[kind_inv[r]]}",
                       _line(path, r))
    n_agent = int((track_rank == 0).sum())
    if n_agent != 1:
        raise BadInput(path, f"{n_agent} AGENT tracks (expected exactly 1)")
    order = np.lexsort((first, track_rank))  # AGENT, AV, OTHERS; then first appearance
    slot = np.empty(A, np.int64)
    slot[order] = np.arange(A)
    pos = np.zeros((A, T, 2), np.float64)
    valid = np.zeros((A, T), bool)
    pos[slot[inv], t_inv] = xy
    valid[slot[inv], t_inv] = True
    kind_names = ("AGENT", "AV", "OTHERS")
    types = [OBJECT_TYPES[kind_names[r]] for r in track_rank[order]]
    lanes_at = None
    if options.get("map"):
        map_path, radius = str(options["map"]), float(options.get("map_radius", 80.0))

        def lanes_at(step: int, focal: int) -> tuple[Lane, ...]:
            # each window's own t = 0: never a later (future) position
            return lanes_near(map_path, city, pos[focal, step], radius)
    meta = {"city": city, "file": path.name, "av_track_id": None}
    av = np.flatnonzero(track_rank[order] == 1)
    if len(av):
        meta["av_track_id"] = str(ids[order[av[0]]])
    return Log(
        scenario_id=path.stem, source="argoverse1", dt=DT, n_past=N_PAST,
        track_ids=[str(ids[k]) for k in order], agent_types=types, positions=pos,
        valid=valid, candidates=[0], lanes_at=lanes_at, meta=meta, time_s=times - times[0],
    )


# ----------------------------------------------------------------------------- maps
class CityLanes:
    """The lanes of one city map, with bounding boxes for a quick radius query."""

    def __init__(self, lanes: list[Lane]):
        self.lanes = lanes
        boxes = np.array([[ln.centerline[:, 0].min(), ln.centerline[:, 1].min(),
                           ln.centerline[:, 0].max(), ln.centerline[:, 1].max()]
                          for ln in lanes], np.float64).reshape(-1, 4)
        self.boxes = boxes

    def near(self, p: np.ndarray, r: float) -> tuple[Lane, ...]:
        b = self.boxes
        hit = np.flatnonzero((b[:, 0] <= p[0] + r) & (b[:, 2] >= p[0] - r)
                             & (b[:, 1] <= p[1] + r) & (b[:, 3] >= p[1] - r))
        out = []
        for k in hit:
            if _segment_distance(self.lanes[k].centerline, p) <= r:
                out.append(self.lanes[k])
        return tuple(out)


def _segment_distance(c: np.ndarray, p: np.ndarray) -> float:
    """Distance from point ``p`` to the polyline ``c`` (its segments, not only its points)."""
    a = np.asarray(c[:-1], np.float64)
    d = np.asarray(c[1:], np.float64) - a
    ll = np.maximum((d * d).sum(axis=1), 1e-12)
    u = np.clip(((p[None, :] - a) * d).sum(axis=1) / ll, 0.0, 1.0)
    q = a + u[:, None] * d
    return float(np.sqrt(((q - p[None, :]) ** 2).sum(axis=1)).min())


def _bool(v: str | None, path: Path, lane: str, key: str) -> bool:
    if v in ("True", "true", "1"):
        return True
    if v in (None, "False", "false", "0"):
        return False
    raise BadInput(path, f"tag {key}={v!r} is not a boolean", f"lane {lane}")


def parse_vector_map(path: Path) -> list[Lane]:
    """Lanes of an Argoverse 1 ``*_vector_map.xml`` (``<node id x y>`` and ``<way lane_id>``
    elements with ``<nd ref>`` and ``<tag k v>`` children)."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as e:
        raise BadInput(path, f"unreadable vector map XML ({e})") from None
    nodes: dict[str, tuple[float, float]] = {}
    lanes: list[Lane] = []
    for el in root:
        if el.tag == "node":
            try:
                nodes[el.attrib["id"]] = (float(el.attrib["x"]), float(el.attrib["y"]))
            except (KeyError, ValueError):
                raise BadInput(path, f"node without numeric id/x/y: {el.attrib}") from None
        elif el.tag == "way":
            lid = el.attrib.get("lane_id")
            if lid is None:
                raise BadInput(path, "way without lane_id")
            refs, tags, pred, succ = [], {}, [], []
            for ch in el:
                if ch.tag == "nd":
                    refs.append(ch.attrib.get("ref"))
                elif ch.tag == "tag":
                    k, v = ch.attrib.get("k"), ch.attrib.get("v")
                    if k == "predecessor":
                        pred.append(v)
                    elif k == "successor":
                        succ.append(v)
                    else:
                        tags[k] = v
            try:
                pts = np.array([nodes[r] for r in refs], np.float64)
            except KeyError as e:
                raise BadInput(path, f"unknown node {e.args[0]}", f"lane {lid}") from None
            if len(pts) < 2:
                continue
            inter = _bool(tags.get("is_intersection"), path, lid, "is_intersection")
            turn = str(tags.get("turn_direction", "NONE")).upper()
            turn = {"LEFT": "left", "RIGHT": "right"}.get(turn, "straight" if inter else "none")

            def nb(v: str | None) -> str | None:
                return None if v in (None, "None", "") else v

            lanes.append(Lane(id=lid, centerline=pts.astype(np.float32), is_intersection=inter,
                              turn_direction=turn, predecessors=tuple(pred),
                              successors=tuple(succ), left_neighbor=nb(tags.get("l_neighbor_id")),
                              right_neighbor=nb(tags.get("r_neighbor_id"))))
    return lanes


@functools.lru_cache(maxsize=4)
def load_maps(path: str) -> dict[str, CityLanes]:
    p = Path(path)
    files = find_files(p, ["*vector_map*.xml", "*.xml"], "vector map XML files")
    out: dict[str, CityLanes] = {}
    for f in files:
        cities = [c for c in CITIES if f"_{c}_" in f.name or f.name.startswith(f"{c}_")]
        if len(cities) != 1:
            raise BadInput(f, "cannot tell the city of this map (its name should contain "
                              "_PIT_ or _MIA_, as the Argoverse map files do)")
        out[cities[0]] = CityLanes(parse_vector_map(f))
    return out


def lanes_near(map_path: str, city: str, p: np.ndarray, radius: float) -> tuple[Lane, ...]:
    maps = load_maps(str(map_path))
    if city not in maps:
        return ()
    return maps[city].near(np.asarray(p, np.float64), radius)


class Argoverse1Reader(Reader):
    name = "argoverse1"
    title = "Argoverse 1.1 motion forecasting (CSV per sequence)"
    item_kind = "sequence"
    options_help = {"map": "vector map XML file or folder (optional)",
                    "map_radius": "metres around the focal agent at t = 0 (default 80)",
                    "step_tolerance": "how far the median step may be off 0.1 s, as a "
                                      "fraction (default 0.1)"}

    def units(self, path: Path, options: dict[str, Any]) -> list[Any]:
        root = Path(path)
        files = find_files(root, ["*.csv"], "CSV files")
        if options.get("map"):
            load_maps(str(options["map"]))  # fail early on a bad map
        base = root if root.is_dir() else root.parent
        return [(str(f), item_name(f, base)) for f in files]

    def read_unit(self, unit: Any, window: Window, options: dict[str, Any]) -> list[ItemResult]:
        file, name = unit
        return [log_result(name, lambda: sequence_log(Path(file), options), window)]

    def notes(self, options: dict[str, Any]) -> list[str]:
        if options.get("map"):
            return [f"lanes from {options['map']} within "
                    f"{float(options.get('map_radius', 80.0)):g} m of the focal agent at t = 0"]
        return ["no map given (--map): argoverse1 scenes have no lanes"]


READER = Argoverse1Reader()
