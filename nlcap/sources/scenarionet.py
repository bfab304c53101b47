"""ScenarioNet pickles (ScenarioDescription dicts: nuScenes, Waymo, AV2, nuPlan, ... all
convert to it).

**Safety.** A pickle can run arbitrary code when loaded. These files are read with a
restricted unpickler that resolves only the globals needed to rebuild numpy arrays
(``numpy.core.multiarray._reconstruct``, ``numpy.ndarray``, ``numpy.dtype``, numpy scalars;
``numpy.core.numeric._frombuffer`` for pickle protocol 5; for protocol 2, ``_codecs.encode``
through a wrapper that only turns a ``str`` into ``latin1`` bytes) and a few builtin
container types; any other global (``os.system``, ``builtins.eval``, ``subprocess.Popen``, a
class of any package) is refused before it is called, so a pickle whose ``__reduce__`` would
run a command fails with "disallowed class" and nothing runs. Protocols 2 to 5 load.

A scenario dict has ``id``, ``length``, ``metadata`` (``dataset``, ``sdc_id``,
``sample_rate``, optionally ``current_time_index``, ``tracks_to_predict``,
``objects_of_interest``), ``tracks`` (id -> ``type``, ``state`` with ``position [T, 2|3]``,
``heading [T]``, ``velocity [T, 2]``, ``valid [T]``) and ``map_features`` (id -> ``type``,
``polyline``, and for lanes optionally ``entry_lanes``, ``exit_lanes``, ``left_neighbor``,
``right_neighbor``). The dataset's own heading is used; a track without one gets its
heading from its positions (causal backward differences, as readers without headings do;
``meta["heading_from_positions"]`` lists those tracks) instead of 0 (a track that never
moves still gets 0). ``metadata.scenario_token``
must be a string or an integer (bytes are decoded). Its velocity is checked (shape,
finite where valid) but not used: the converters store a forward difference (in the
nuScenes pickles ``velocity[t] == (position[t + 1] - position[t]) / dt`` exactly), which
holds the first future position at t = 0; the velocity is computed causally from the
positions instead, per window, as for Argoverse 1 and ETH/UCY.

Windows: where the metadata has ``current_time_index`` (converted Waymo logs) the observed
part ends there and the rest is the future; otherwise the source dataset's protocol
(nuScenes 2 s + 6 s: 21 + 60 steps at 10 Hz; Waymo 11 + 80; AV2 50 + 60; nuPlan 21 + 80;
anything else 11 + 80), one window at the start of the log unless ``--stride`` asks for
more. Focal candidates: ``tracks_to_predict``, then ``objects_of_interest``, then the SDC.

Agent types (MetaDrive's): VEHICLE, PEDESTRIAN, CYCLIST as such; TRAFFIC_CONE,
TRAFFIC_BARRIER, TRAFFIC_OBJECT, TRAFFIC_LIGHT, OTHER, UNSET, UNKNOWN -> unknown; anything
else is bad input. Where a track's ``metadata["type"]`` holds the source's finer class, a
VEHICLE that is a ``vehicle.bus*`` / ``vehicle.truck*`` becomes ``bus`` / ``truck`` and a
CYCLIST that is a ``vehicle.motorcycle`` becomes ``motorcycle`` (nuScenes names; the
Scene contract has these types). Lanes: every ``LANE_*`` map feature (centerline = polyline x, y); no
intersection flag or turn direction is given (``unknown``).
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from ..scene import Lane, heading_from_positions
from .common import BadInput, ItemResult, Log, Reader, Window, find_files, item_name, \
    log_result

INDEX_FILES = {"dataset_summary.pkl", "dataset_mapping.pkl"}

_NUMPY_GLOBALS = {
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy", "ndarray"), ("numpy", "dtype"),
}
_FROMBUFFER = {("numpy._core.numeric", "_frombuffer"), ("numpy.core.numeric", "_frombuffer")}
_BUILTINS = {"set", "frozenset", "complex", "bytearray", "slice", "range"}

OBJECT_TYPES = {
    "VEHICLE": "vehicle", "PEDESTRIAN": "pedestrian", "CYCLIST": "cyclist",
    "TRAFFIC_CONE": "unknown", "TRAFFIC_BARRIER": "unknown", "TRAFFIC_OBJECT": "unknown",
    "TRAFFIC_LIGHT": "unknown", "OTHER": "unknown", "UNSET": "unknown", "UNKNOWN": "unknown",
}
# the dataset's own finer class (a track's metadata["type"], e.g. nuScenes'
# "vehicle.bus.rigid") where the Scene contract has one: prefix -> (MetaDrive type, type)
_FINER = (("vehicle.bus", "VEHICLE", "bus"), ("vehicle.truck", "VEHICLE", "truck"),
          ("vehicle.motorcycle", "CYCLIST", "motorcycle"))


def _refined_type(typ: str, md: Any) -> str:
    fine = md.get("type") if isinstance(md, dict) else None
    if isinstance(fine, str):
        for prefix, coarse, name in _FINER:
            if typ == coarse and fine.startswith(prefix):
                return name
    return OBJECT_TYPES[typ]


# dataset name in metadata -> (observed steps, future steps) at 10 Hz
PROTOCOLS = {"nuscenes": (21, 60), "waymo": (11, 80), "av2": (50, 60), "argoverse2": (50, 60),
             "nuplan": (21, 80)}
DEFAULT_PROTOCOL = (11, 80)


class DisallowedPickle(pickle.UnpicklingError):
    pass


def _frombuffer(buf: Any, dtype: Any, shape: Any, order: Any, *rest: Any) -> np.ndarray:
    """numpy's protocol-5 array constructor, on in-band buffers and non-object dtypes only."""
    try:
        from numpy._core.numeric import _frombuffer as fb
    except ImportError:  # numpy < 2
        from numpy.core.numeric import _frombuffer as fb  # type: ignore[no-redef]
    if not isinstance(buf, (bytes, bytearray, memoryview, pickle.PickleBuffer)) \
            or not isinstance(dtype, np.dtype) or dtype.hasobject:
        raise DisallowedPickle(f"_frombuffer with a {type(buf).__name__} buffer and dtype "
                               f"{dtype!r} is not allowed")
    return fb(buf, dtype, shape, order, *rest)


def _latin1_encode(obj: Any, encoding: Any = "utf-8", *rest: Any) -> bytes:
    """``_codecs.encode`` as protocol 2 uses it for bytes: ``(str, "latin1")`` only."""
    if type(obj) is not str or encoding not in ("latin1", "latin-1") or rest:
        raise DisallowedPickle(f"_codecs.encode is only allowed as (str, 'latin1'), got "
                               f"({type(obj).__name__}, {encoding!r})")
    return obj.encode("latin1")


class RestrictedUnpickler(pickle.Unpickler):
    """Resolves numpy array reconstruction and builtin containers only."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _NUMPY_GLOBALS:
            import numpy._core.multiarray as ma

            if name == "_reconstruct":
                return ma._reconstruct
            if name == "scalar":
                return ma.scalar
            return getattr(np, name)
        if (module, name) in _FROMBUFFER:
            return _frombuffer
        if (module, name) == ("_codecs", "encode"):
            return _latin1_encode
        # protocols 0-2 name the builtins module __builtin__ (Python 2's name)
        if module in ("builtins", "__builtin__") and name in _BUILTINS:
            import builtins

            return getattr(builtins, name)
        raise DisallowedPickle(f"disallowed class {module}.{name} (only numpy arrays and "
                               "builtin types may appear in a ScenarioNet pickle)")

    def persistent_load(self, pid: Any) -> Any:
        raise DisallowedPickle("persistent ids are not allowed")


def safe_load(data: bytes) -> Any:
    """Unpickle ``data`` with :class:`RestrictedUnpickler`."""
    return RestrictedUnpickler(io.BytesIO(data)).load()


def load_pickle(path: Path) -> Any:
    if path.stat().st_size == 0:
        raise BadInput(path, "empty file")
    try:
        return safe_load(path.read_bytes())
    except DisallowedPickle as e:
        raise BadInput(path, str(e)) from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError,
            IndexError, KeyError, MemoryError, UnicodeDecodeError) as e:
        raise BadInput(path, f"corrupt pickle ({type(e).__name__}: {e})") from None


def _ids(v: Any) -> list[str]:
    if v is None:
        return []
    if isinstance(v, (str, int, np.integer)):
        return [str(v)]
    out = []
    for x in v:
        if isinstance(x, dict):
            x = x.get("feature_id", x.get("id"))
        if x is not None:
            out.append(str(x))
    return out


def _integer(path: Path, v: Any, key: str) -> int:
    """``v`` as an int (an integral float or numpy number too), or :class:`BadInput`."""
    try:
        f = float(v)
        if not f.is_integer():
            raise ValueError
        return int(f)
    except (TypeError, ValueError, OverflowError):
        raise BadInput(path, f"{key} is not an integer: {v!r}") from None


def _entries(path: Path, md: dict, key: str) -> list[tuple[Any, Any]]:
    """``(key, value)`` pairs of the metadata mapping or list ``md[key]`` (a list gives
    ``(index, item)``), or :class:`BadInput` when it is neither."""
    v = md.get(key)
    if v is None:
        return []
    if isinstance(v, dict):
        return list(v.items())
    if isinstance(v, (set, frozenset)):
        v = sorted(v, key=str)
    if isinstance(v, (list, tuple, np.ndarray)):
        return list(enumerate(v))
    raise BadInput(path, f"metadata {key} is a {type(v).__name__} ({v!r}), not a dict or list")


def _token(path: Path, v: Any) -> str | int | None:
    """``metadata.scenario_token`` as a JSON value: a string, an integer or None (bytes are
    decoded, numpy integers and strings unwrapped); anything else is bad input."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, bytes):
        try:
            return v.decode("utf-8")
        except UnicodeDecodeError:
            raise BadInput(path, "metadata.scenario_token: bytes that are not UTF-8") from None
    if v is None or isinstance(v, str) or (isinstance(v, int) and not isinstance(v, bool)):
        return v
    raise BadInput(path, f"metadata.scenario_token is a {type(v).__name__}, expected a string")


def scenario_log(path: Path, d: Any) -> Log:
    if not isinstance(d, dict):
        raise BadInput(path, f"top level is a {type(d).__name__}, not a ScenarioDescription dict")
    for k in ("tracks", "metadata"):
        if k not in d:
            raise BadInput(path, f"missing key {k!r}")
    md = d["metadata"] if isinstance(d["metadata"], dict) else {}
    tracks = d["tracks"]
    if not isinstance(tracks, dict) or not tracks:
        raise BadInput(path, "no tracks")
    T = _integer(path, d.get("length") or 0, "length")
    ids = [str(k) for k in tracks]
    A = len(ids)
    pos = heading = velocity = valid = None
    types = []
    no_heading: list[int] = []  # tracks whose state has no heading
    for a, (tid, tr) in enumerate(tracks.items()):
        where = f"track {tid}"
        if not isinstance(tr, dict) or "state" not in tr or "type" not in tr:
            raise BadInput(path, "track without type/state", where)
        st = tr["state"]
        try:
            p = np.asarray(st["position"], np.float64)
            v = np.asarray(st["valid"]).astype(bool).reshape(-1)
        except (KeyError, TypeError, ValueError) as e:
            raise BadInput(path, f"state without usable position/valid ({e})", where) from None
        if T == 0:
            T = len(v)
        if p.ndim != 2 or p.shape[0] != T or p.shape[1] < 2 or len(v) != T:
            raise BadInput(path, f"position {p.shape} / valid {v.shape} do not match length "
                                 f"{T}", where)
        if pos is None:
            pos = np.zeros((A, T, 2))
            heading = np.zeros((A, T))
            velocity = np.zeros((A, T, 2))
            valid = np.zeros((A, T), bool)
        pos[a] = p[:, :2]
        valid[a] = v
        h = st.get("heading")
        if h is not None:
            try:
                h = np.asarray(h, np.float64).reshape(-1)
            except (TypeError, ValueError) as e:
                raise BadInput(path, f"heading is not numeric ({e})", where) from None
            if len(h) != T:
                raise BadInput(path, f"heading has {len(h)} steps, expected {T}", where)
            heading[a] = h
        else:
            no_heading.append(a)
        vel = st.get("velocity")
        if vel is not None:
            try:
                vel = np.asarray(vel, np.float64)
            except (TypeError, ValueError) as e:
                raise BadInput(path, f"velocity is not numeric ({e})", where) from None
            if vel.ndim != 2 or vel.shape[0] != T or vel.shape[1] < 2:
                raise BadInput(path, f"velocity {vel.shape}, expected ({T}, 2)", where)
            velocity[a] = vel[:, :2]
        # the first valid step where a field is not finite, naming the field
        fields = (("position", pos[a]), ("heading", heading[a]), ("velocity", velocity[a]))
        bad = [v & ~(np.isfinite(x) if x.ndim == 1 else np.isfinite(x).all(1))
               for _, x in fields]
        if any(b.any() for b in bad):
            t = min(int(np.argmax(b)) for b in bad if b.any())
            name, x = next((n, x) for (n, x), b in zip(fields, bad) if b[t])
            val = x[t].tolist() if x.ndim > 1 else float(x[t])
            raise BadInput(path, f"step {t}: {name} is not finite ({val})", where)
        typ = str(tr["type"])
        if typ not in OBJECT_TYPES:
            raise BadInput(path, f"unknown object type {typ!r}", where)
        types.append(_refined_type(typ, tr.get("metadata")))
    assert pos is not None and valid is not None
    if no_heading:  # from the positions, causally (as readers without headings do), not 0
        k = np.asarray(no_heading)
        heading[k] = heading_from_positions(pos[k], valid[k])
    index = {t: k for k, t in enumerate(ids)}
    cands: list[int] = []

    def add(x: Any) -> None:
        k = index.get(str(x))
        if k is not None and k not in cands:
            cands.append(k)

    for key, val in _entries(path, md, "tracks_to_predict"):
        add(val.get("track_id", key) if isinstance(val, dict) else val)
    ooi_is_dict = isinstance(md.get("objects_of_interest"), dict)
    for key, val in _entries(path, md, "objects_of_interest"):
        add(key if ooi_is_dict else val)
    add(md.get("sdc_id"))
    if not cands:
        raise BadInput(path, "no focal candidate: metadata names no sdc_id, tracks_to_predict "
                             "or objects_of_interest among the tracks")
    dataset = str(md.get("dataset", "")).lower()
    if md.get("current_time_index") is not None:
        cti = _integer(path, md["current_time_index"], "metadata current_time_index")
        if not 0 <= cti < T:
            raise BadInput(path, f"metadata current_time_index {cti} is outside 0..{T - 1}")
        n_past = cti + 1
        future = None
    else:
        n_past, future = PROTOCOLS.get(dataset, DEFAULT_PROTOCOL)
    try:
        dt = float(md.get("sample_rate") or 0.1)
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError
    except (TypeError, ValueError, OverflowError):
        raise BadInput(path, "metadata sample_rate is not a positive number of seconds: "
                             f"{md.get('sample_rate')!r}") from None
    lanes = []
    short = 0
    feats = d.get("map_features") or {}
    if not isinstance(feats, dict):
        raise BadInput(path, "map_features is not a dict")
    for fid, f in feats.items():
        if not isinstance(f, dict) or not str(f.get("type", "")).startswith("LANE"):
            continue
        try:
            c = np.asarray(f.get("polyline"), np.float64)
        except (TypeError, ValueError):
            raise BadInput(path, "polyline is not numeric", f"map feature {fid}") from None
        if c.ndim != 2 or c.shape[0] < 2 or c.shape[1] < 2:
            short += 1
            continue
        if not np.isfinite(c[:, :2]).all():
            raise BadInput(path, "non-finite polyline point", f"map feature {fid}")
        left, right = _ids(f.get("left_neighbor")), _ids(f.get("right_neighbor"))
        lanes.append(Lane(id=str(fid), centerline=c[:, :2].astype(np.float32),
                          predecessors=tuple(_ids(f.get("entry_lanes"))),
                          successors=tuple(_ids(f.get("exit_lanes"))),
                          left_neighbor=left[0] if left else None,
                          right_neighbor=right[0] if right else None))
    meta: dict[str, Any] = {"file": path.name, "dataset": dataset or None,
                            "sdc_id": str(md["sdc_id"]) if md.get("sdc_id") is not None else None,
                            "scenario_token": _token(path, md.get("scenario_token"))}
    if no_heading:
        meta["heading_from_positions"] = [ids[a] for a in no_heading]
    if short:
        meta["lanes_too_short"] = short
    sid = str(d.get("id") or md.get("scenario_id") or path.stem)
    # velocity=None: computed causally per window (the stored one is a forward difference,
    # which holds the next, future position)
    return Log(scenario_id=sid, source="scenarionet", dt=dt, n_past=n_past, track_ids=ids,
               agent_types=types, positions=pos, valid=valid, heading=heading,
               velocity=None, candidates=cands, lanes=tuple(lanes), meta=meta,
               default_future=future)


class ScenarioNetReader(Reader):
    name = "scenarionet"
    title = "ScenarioNet ScenarioDescription pickles"
    item_kind = "scenario"

    def units(self, path: Path, options: dict[str, Any]) -> list[Any]:
        root = Path(path)
        files = find_files(root, ["*.pkl"], "scenario pickles",
                           exclude=lambda p: p.name in INDEX_FILES)
        base = root if root.is_dir() else root.parent
        return [(str(f), item_name(f, base)) for f in files]

    def read_unit(self, unit: Any, window: Window, options: dict[str, Any]) -> list[ItemResult]:
        file, name = unit
        p = Path(file)
        return [log_result(name, lambda: scenario_log(p, load_pickle(p)), window)]


READER = ScenarioNetReader()
