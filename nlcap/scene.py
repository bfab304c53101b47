"""The Scene contract: the one record every source reader produces.

A :class:`Scene` is immutable. Arrays are float32 metres / radians in the *world* frame:

=============  ==============  ===========================================================
field          shape / type    meaning
=============  ==============  ===========================================================
scenario_id    str             unique id within its source
source         str             reader name ("sumo", "argoverse1", "womd", ...)
dt             float           seconds between steps
n_past         int             number of observed steps; step ``n_past - 1`` is t = 0
track_ids      tuple[str]      one per agent, A agents
agent_types    tuple[str]      one of :data:`AGENT_TYPES` per agent
positions      [A, T, 2] f32   x, y in metres
heading        [A, T] f32      yaw in radians, counter-clockwise from +x
velocity       [A, T, 2] f32   m/s
valid          [A, T] bool     False where the agent was not observed
focal          int             index of the focal agent (always valid at t = 0)
lanes          tuple[Lane]     centerline polylines with attributes
meta           dict            JSON-serialisable extras (e.g. the simulator's ground truth)
=============  ==============  ===========================================================

Invalid steps carry zeros in the arrays and ``valid == False``; consumers must read the mask,
never the value (no sentinel can leak into a metric).

Models read an agent-centric view: translate to the focal agent's position at t = 0 and
rotate so that its heading there points along +x (:meth:`Scene.frame`,
:func:`to_frame`, :func:`from_frame`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

AGENT_TYPES = ("vehicle", "pedestrian", "cyclist", "motorcycle", "bus", "truck", "unknown")
TURN_DIRECTIONS = ("straight", "left", "right", "uturn", "none", "unknown")


class SceneError(ValueError):
    """A scene that violates the contract; the message names the scene and the field."""


def _frozen(a: np.ndarray, dtype: Any) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Lane:
    """A lane centerline polyline with its graph links.

    ``centerline`` is ``[P, 2]`` float32 (P >= 2), ordered in the direction of travel.
    ``turn_direction`` is one of :data:`TURN_DIRECTIONS` ("unknown" where the source does
    not say, "none" for a lane that is not a turn).
    """

    id: str
    centerline: np.ndarray
    is_intersection: bool = False
    turn_direction: str = "unknown"
    predecessors: tuple[str, ...] = ()
    successors: tuple[str, ...] = ()
    left_neighbor: str | None = None
    right_neighbor: str | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.centerline, dtype=np.float32)
        if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
            raise SceneError(f"lane {self.id!r}: centerline must be [P>=2, 2], got {c.shape}")
        if not np.isfinite(c).all():
            raise SceneError(f"lane {self.id!r}: centerline has NaN or infinite points")
        if self.turn_direction not in TURN_DIRECTIONS:
            raise SceneError(
                f"lane {self.id!r}: turn_direction {self.turn_direction!r} not in {TURN_DIRECTIONS}"
            )
        object.__setattr__(self, "id", str(self.id))
        object.__setattr__(self, "centerline", _frozen(c, np.float32))
        object.__setattr__(self, "is_intersection", bool(self.is_intersection))
        object.__setattr__(self, "predecessors", tuple(str(p) for p in self.predecessors))
        object.__setattr__(self, "successors", tuple(str(s) for s in self.successors))
        for side in ("left_neighbor", "right_neighbor"):
            v = getattr(self, side)
            object.__setattr__(self, side, None if v is None else str(v))

    @classmethod
    def many(cls, ids: Sequence[str], points: np.ndarray, offsets: np.ndarray,
             is_intersection: Sequence[bool], turn_direction: Sequence[str],
             predecessors: Sequence[Sequence[str] | None],
             successors: Sequence[Sequence[str] | None],
             left_neighbor: Sequence[str | None], right_neighbor: Sequence[str | None],
             typed: bool = False) -> list["Lane"]:
        """L lanes from columns, as the dataset reader holds them: ``points`` is every
        centerline's flat x, y values one after another and lane k owns
        ``points[offsets[k]:offsets[k + 1]]``. The same lanes and the same checks as L calls
        of the constructor, run once over all of them (a dataset of many scenes spends most
        of its loading time constructing lanes one by one otherwise); the centerlines are
        read-only views of one float32 copy of ``points``. ``typed``: the values already
        have the fields' types (str ids, bool flags, lists of str), as a typed Arrow column
        gives them, so the per-value conversions are skipped."""
        offsets = np.asarray(offsets, np.int64)
        n = len(offsets) - 1
        counts = np.diff(offsets)
        for k in np.nonzero((counts < 4) | (counts % 2 != 0))[0][:1]:
            got = (int(counts[k]) // 2, 2) if counts[k] % 2 == 0 else f"{int(counts[k])} values"
            raise SceneError(f"lane {ids[k]!r}: centerline must be [P>=2, 2], got {got}")
        flat = np.array(points[offsets[0]:offsets[-1]], np.float32)
        bad = np.nonzero(~np.isfinite(flat))[0]
        if len(bad):
            k = int(np.searchsorted(offsets, bad[0] + offsets[0], side="right")) - 1
            raise SceneError(f"lane {ids[k]!r}: centerline has NaN or infinite points")
        for k, t in enumerate(turn_direction):
            if t not in TURN_DIRECTIONS:
                raise SceneError(f"lane {ids[k]!r}: turn_direction {t!r} not in "
                                 f"{TURN_DIRECTIONS}")
        flat.setflags(write=False)
        b = ((offsets - offsets[0]) // 2).tolist()  # point bounds of each lane
        flat2 = flat.reshape(-1, 2)
        points2 = [flat2[b[k]:b[k + 1]] for k in range(n)]
        new = object.__new__
        out = []
        if typed and (None in ids or None in is_intersection or None in itertools.chain(
                itertools.chain.from_iterable(filter(None, predecessors)),
                itertools.chain.from_iterable(filter(None, successors)))):
            typed = False  # nulls (a damaged file): convert them as the constructor does
        if typed:  # the same fields without the per-value conversions
            for k in range(n):
                ln = new(cls)
                pr, su = predecessors[k], successors[k]
                ln.__dict__.update({
                    "id": ids[k], "centerline": points2[k],
                    "is_intersection": is_intersection[k], "turn_direction": turn_direction[k],
                    "predecessors": tuple(pr) if pr else (), "successors": tuple(su) if su else (),
                    "left_neighbor": left_neighbor[k], "right_neighbor": right_neighbor[k]})
                out.append(ln)
            return out
        for k in range(n):
            ln = new(cls)
            left, right = left_neighbor[k], right_neighbor[k]
            # the instance's fields at once (the class is frozen: no setattr)
            ln.__dict__.update({
                "id": str(ids[k]), "centerline": points2[k],
                "is_intersection": bool(is_intersection[k]),
                "turn_direction": turn_direction[k],
                "predecessors": tuple(map(str, predecessors[k] or ())),
                "successors": tuple(map(str, successors[k] or ())),
                "left_neighbor": None if left is None else str(left),
                "right_neighbor": None if right is None else str(right)})
            out.append(ln)
        return out

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Lane):
            return NotImplemented
        return (self.id, self.is_intersection, self.turn_direction, self.predecessors,
                self.successors, self.left_neighbor, self.right_neighbor) == (
            other.id, other.is_intersection, other.turn_direction, other.predecessors,
            other.successors, other.left_neighbor, other.right_neighbor) and np.array_equal(
            self.centerline, other.centerline)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Scene:
    scenario_id: str
    source: str
    dt: float
    n_past: int
    track_ids: tuple[str, ...]
    agent_types: tuple[str, ...]
    positions: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    focal: int = 0
    lanes: tuple[Lane, ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        sid = f"scene {self.scenario_id!r} ({self.source})"
        pos = np.asarray(self.positions, dtype=np.float32)
        if pos.ndim != 3 or pos.shape[2] != 2:
            raise SceneError(f"{sid}: positions must be [A, T, 2], got {pos.shape}")
        a, t, _ = pos.shape
        if a < 1 or t < 2:
            raise SceneError(f"{sid}: need at least 1 agent and 2 steps, got A={a}, T={t}")
        valid = np.asarray(self.valid, dtype=bool)
        heading = np.asarray(self.heading, dtype=np.float32)
        vel = np.asarray(self.velocity, dtype=np.float32)
        for name, arr, shape in (
            ("valid", valid, (a, t)),
            ("heading", heading, (a, t)),
            ("velocity", vel, (a, t, 2)),
        ):
            if arr.shape != shape:
                raise SceneError(f"{sid}: {name} must have shape {shape}, got {arr.shape}")
        if len(self.track_ids) != a or len(self.agent_types) != a:
            raise SceneError(
                f"{sid}: {a} agents but {len(self.track_ids)} track_ids and "
                f"{len(self.agent_types)} agent_types"
            )
        if len(set(map(str, self.track_ids))) != a:
            raise SceneError(f"{sid}: duplicate track ids")
        bad_types = sorted(set(self.agent_types) - set(AGENT_TYPES))
        if bad_types:
            raise SceneError(f"{sid}: unknown agent types {bad_types}; allowed: {AGENT_TYPES}")
        if not (0 < int(self.n_past) <= t):
            raise SceneError(f"{sid}: n_past={self.n_past} outside 1..{t}")
        if not (float(self.dt) > 0 and np.isfinite(self.dt)):
            raise SceneError(f"{sid}: dt must be positive, got {self.dt}")
        if not (0 <= int(self.focal) < a):
            raise SceneError(f"{sid}: focal index {self.focal} outside 0..{a - 1}")
        if not valid[int(self.focal), int(self.n_past) - 1]:
            raise SceneError(f"{sid}: the focal agent is not valid at t = 0")
        for name, arr in (("positions", pos), ("heading", heading), ("velocity", vel)):
            fin = np.isfinite(arr) if arr.ndim == 2 else np.isfinite(arr).all(axis=-1)
            if not (fin | ~valid).all():
                rows = np.argwhere(~fin & valid)[:3].tolist()
                raise SceneError(f"{sid}: NaN or infinite {name} at valid [agent, step] {rows}")
        # Invalid steps hold zeros: no sentinel can leak.
        pos = np.where(valid[..., None], pos, 0.0)
        vel = np.where(valid[..., None], vel, 0.0)
        heading = np.where(valid, heading, 0.0)
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("scenario_id", str(self.scenario_id))
        set_("source", str(self.source))
        set_("dt", float(self.dt))
        set_("n_past", int(self.n_past))
        set_("focal", int(self.focal))
        set_("track_ids", tuple(str(x) for x in self.track_ids))
        set_("agent_types", tuple(str(x) for x in self.agent_types))
        set_("positions", _frozen(pos, np.float32))
        set_("heading", _frozen(heading, np.float32))
        set_("velocity", _frozen(vel, np.float32))
        set_("valid", _frozen(valid, bool))
        set_("lanes", tuple(self.lanes))
        set_("meta", dict(self.meta))

    # ------------------------------------------------------------------ shape helpers
    @property
    def n_agents(self) -> int:
        return self.positions.shape[0]

    @property
    def n_steps(self) -> int:
        return self.positions.shape[1]

    @property
    def n_future(self) -> int:
        return self.n_steps - self.n_past

    def replace(self, **changes: Any) -> "Scene":
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ frames
    def frame(self, agent: int | None = None) -> tuple[np.ndarray, float]:
        """Origin ``[2]`` and yaw of an agent (default: the focal one) at t = 0."""
        i = self.focal if agent is None else int(agent)
        t0 = self.n_past - 1
        if not self.valid[i, t0]:
            raise SceneError(f"scene {self.scenario_id!r}: agent {i} is not valid at t = 0")
        return self.positions[i, t0].astype(np.float64), float(self.heading[i, t0])

    def fingerprint(self) -> str:
        """A content hash of everything in the scene (arrays, lanes, meta)."""
        h = hashlib.sha256()
        for part in (self.scenario_id, self.source, repr(self.dt), str(self.n_past),
                     "|".join(self.track_ids), "|".join(self.agent_types), str(self.focal)):
            h.update(part.encode())
            h.update(b"\0")
        for arr in (self.positions, self.heading, self.velocity, self.valid):
            h.update(arr.tobytes())
        for ln in self.lanes:
            h.update(json.dumps([ln.id, ln.is_intersection, ln.turn_direction, ln.predecessors,
                                 ln.successors, ln.left_neighbor, ln.right_neighbor]).encode())
            h.update(ln.centerline.tobytes())
        h.update(json.dumps(self.meta, sort_keys=True, default=str).encode())
        return h.hexdigest()


def rotation(yaw: float) -> np.ndarray:
    """2x2 matrix that rotates world vectors into a frame whose +x axis points along ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, s], [-s, c]], dtype=np.float64)


def to_frame(points: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """World ``[..., 2]`` points into the frame at ``origin`` with heading ``yaw``.

    Computed in float64; the result has the input's float dtype.
    """
    p = np.asarray(points)
    out = (p.astype(np.float64) - np.asarray(origin, np.float64)) @ rotation(yaw).T
    return out.astype(p.dtype if p.dtype.kind == "f" else np.float64)


def from_frame(points: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """Inverse of :func:`to_frame`: frame ``[..., 2]`` points back to the world."""
    p = np.asarray(points)
    out = p.astype(np.float64) @ rotation(yaw) + np.asarray(origin, np.float64)
    return out.astype(p.dtype if p.dtype.kind == "f" else np.float64)


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _backward_diff(positions: np.ndarray, valid: np.ndarray, n_past: int | None):
    """Per-step displacement ``[A, T, 2]`` and its mask, causal at the observation boundary.

    Step t uses t-1 -> t. The first valid step of a run uses the forward displacement t -> t+1,
    except at t = 0 (step ``n_past - 1``), where that would read the future.
    """
    pos = np.asarray(positions, np.float64)
    valid = np.asarray(valid, bool)
    a, t, _ = pos.shape
    d = np.zeros_like(pos)
    ok = np.zeros((a, t), bool)
    seg = np.diff(pos, axis=1)
    seg_ok = valid[:, 1:] & valid[:, :-1]
    d[:, 1:][seg_ok] = seg[seg_ok]
    ok[:, 1:] = seg_ok
    # first step of a run: forward difference
    first = valid.copy()
    first[:, 1:] &= ~valid[:, :-1]
    fwd = first[:, :-1] & seg_ok
    if n_past is not None and 0 < n_past <= t - 1:
        fwd[:, n_past - 1] = False
    d[:, :-1][fwd] = seg[fwd]
    ok[:, :-1] |= fwd
    return d, ok


def velocity_from_positions(positions: np.ndarray, valid: np.ndarray, dt: float,
                            n_past: int | None = None) -> np.ndarray:
    """Velocity ``[A, T, 2]`` in m/s from backward differences: no future leaks into the past.

    Steps with no valid neighbour get zero velocity.
    """
    d, _ = _backward_diff(positions, valid, n_past)
    return (d / dt).astype(np.float32)


def heading_from_positions(positions: np.ndarray, valid: np.ndarray, n_past: int | None = None,
                           min_step: float = 0.05) -> np.ndarray:
    """Yaw ``[A, T]`` from backward differences of the same trajectory (causal).

    Steps that move less than ``min_step`` metres keep the last heading of a moving step
    (forward-filled within the agent; 0 before the first one).
    """
    d, ok = _backward_diff(positions, valid, n_past)
    moving = ok & (np.linalg.norm(d, axis=-1) >= min_step)
    yaw = np.arctan2(d[..., 1], d[..., 0])
    a, t = moving.shape
    idx = np.where(moving, np.arange(t)[None, :], -1)
    idx = np.maximum.accumulate(idx, axis=1)
    out = np.where(idx >= 0, np.take_along_axis(yaw, np.maximum(idx, 0), axis=1), 0.0)
    return out.astype(np.float32)


def stack_agents(arrays: Sequence[np.ndarray]) -> np.ndarray:
    return np.stack([np.asarray(x) for x in arrays], axis=0)
