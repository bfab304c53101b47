"""The paper's synthetic language: predefined filters that describe each agent's future.

Every filter labels each step of an agent's window; runs of one label become *segments*
``(token, start, end)`` (inclusive window steps); segments ending at or before t = 0 (step
``n_past - 1``) are dropped and their starts clipped to t = 0. The description is a greedy,
non-overlapping chain: segments are taken in order of start, a segment that overlaps the
last chosen one is skipped, and among segments starting together one is chosen at random
(seeded), which imitates selective human descriptions. With ``chain="families"`` there is
one such chain per word family (speed, acceleration, turn, lane, interaction) and they are
merged in order of start, so concurrent words are all kept and the reference no longer
depends on a coin flip (``bench/recall_ceiling.py`` measures what that does to the token
recall an oracle can reach). At most ``max_tokens`` content
tokens (``Follow Agent#2`` counts two). The stored layout for a model is M = 10 slots,
``<bos>``, up to 8 content tokens, ``<eos>``, then ``<pad>`` (see :func:`description_ids`).

Filters (thresholds in :class:`SyntheticConfig`, SI units so that they hold at any ``dt``):

==================  ==========================================================================
token               rule
==================  ==========================================================================
MoveFast / MoveSlow speed (norm of the x, y displacement per second) >= ``fast_speed`` /
/ Stop              >= ``slow_speed`` / below, with hysteresis (``fast_hysteresis``,
                    ``stop_hysteresis``) so noisy tracks do not flap. The official code put
                    the time column in the norm, so Stop never fired there; we do the norm
                    over x, y only.
SpeedUp / SlowDown  the mean acceleration over the ``accel_window`` before the step and the one
                    after are both >= +``accel`` or both <= -``accel``; a window whose standard
                    deviation exceeds ``accel_std`` is noise and closes the open segment.
TurnLeft /          the same on the heading rate (heading from the motion, wrapped to +-180 deg,
TurnRight           held while the agent moves slower than ``heading_min_speed``); a turn
                    segment must also change the heading by ``turn_min_angle`` from a window
                    before it to a window after it (lane changes and jitter do not).
LaneKeep /          closest lanes: those within ``lane_tie`` metres, else the nearest. Before /
LaneChangeLeft /    after window sets that share a lane, or are linked by successors /
LaneChangeRight     predecessors (depth 2), are LaneKeep; an after-lane that is the left / right
                    neighbour (lane graph) of a before-lane is a change to that side (maps with
                    no neighbour links: the signed normal offsets decide). Steps whose closest
                    set holds an intersection lane, or whose windows hold more than
                    ``lane_window_max_lanes`` lanes, are skipped (the open label carries on);
                    a nearest lane over ``lane_max_dist`` closes the segment. A change still
                    under way where the trajectory ends (``lane_change_end_offset`` off the
                    centreline, moving to a neighbour lane) is labelled at the last step.
                    Without a map no lane token is produced.
Follow Agent#k      the other agent is ahead (``follow_min_gap`` .. ``follow_max_gap``) on the
                    target's path: on a lane the target occupies at that step or later (or a
                    successor of its last lane, ``follow_successor_depth``) when there is a
                    map, or within ``follow_lateral`` of the target's own later trajectory (the
                    paper's path overlap), or, without a map, within ``follow_lateral`` of the
                    target's heading line, ahead by more than twice that offset and heading
                    within ``follow_max_heading_diff``; the nearest such agent only (the
                    immediate leader); for at least ``follow_min_duration``.
Yield Agent#k       paths meet (within ``yield_buffer``, or cross), the other agent reaches the
                    meeting area more than ``yield_time_gap`` before the target, both approach
                    from more than ``yield_prefix`` away, the other agent starts more than
                    ``yield_initial_distance`` from the target's approach, and the target slows
                    on its approach (drops by ``yield_min_slowdown`` or nearly stops), slowest
                    (within ``yield_stop_speed`` of its least speed) at most ``yield_wait_lag``
                    after the other reaches the area (it waits for the other, rather than
                    slowing for its own turn after it passed); an other that reaches the
                    area only on its extension, past its last observed step, must still
                    be moving then (at ``yield_stop_speed`` on average over its last
                    ``yield_other_moving`` seconds: one standing at a red light has not
                    passed first, whatever its extrapolated path says). Paths
                    are the window trajectories at ``yield_time_step`` (with each track's
                    first and last observed points, sampled or not); with a map, at a
                    junction they are extended along the lane graph (``yield_extend`` metres,
                    arrival times extrapolated) because the meeting area often lies beyond
                    the window's end: from the lane under the agent's end (start) point that
                    runs within ``yield_lane_heading`` of its heading (in a junction the
                    nearest lane is often another connection's) through unique successors
                    (predecessors), where that chain holds a junction lane, so also from a
                    lane leading into one. Where the target's lane forks ahead (a vehicle
                    at the stop line: its way on is not known yet), ``yield_fork="any"``
                    extends its path along each way on and needs one to meet the other's as
                    above ("every": each; "stop": the path ends at the fork). The
                    segment runs from the other agent's arrival to the target's.
==================  ==========================================================================

Trajectories with fewer than ``min_valid_fraction`` valid steps, not observed at t = 0,
moving less than ``min_displacement`` from first to last valid point, or whose future
segments reverse between opposite meanings (left/right, up/down) more than
``max_reversals`` times get no description. ``Agent#k`` is the other agent's slot (k - 1)
in :func:`nlcap.data.select_agents` (scene, 4); references to agents outside the selection
are dropped before the chain is built.

Everything runs vectorised with numpy over all agents of many scenes at once (scenes are
grouped by ``(n_steps, n_past, dt)`` and processed in chunks of ``chunk_scenes``).
The random tie-break is a hash of (seed, scenario id, agent, segment), so a scene's
description does not depend on which other scenes share its batch.

The dataset column written by ``nlcap annotate`` is ``descriptions``: per scene, a list over
ALL scene agents (scene order, ``scene.track_ids``) of a list of content-token strings
(no specials); an empty list means no description.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import numbers
import operator
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from ..data import gc_paused
from ..scene import Scene
from ..vocab.base import AGENT_TOKENS, SYNTHETIC_WORDS

# Segment token codes (index into SEGMENT_TOKENS; 0 = none).
SEGMENT_TOKENS = (
    "", "MoveFast", "MoveSlow", "Stop", "SpeedUp", "SlowDown", "TurnLeft", "TurnRight",
    "LaneKeep", "LaneChangeLeft", "LaneChangeRight", "Follow", "Yield",
)
assert set(SEGMENT_TOKENS[1:]) == set(SYNTHETIC_WORDS) - set(AGENT_TOKENS)
TOK = {t: i for i, t in enumerate(SEGMENT_TOKENS) if t}
#: Token pairs of opposite meaning (for the oscillation rule).
OPPOSITES = (("TurnLeft", "TurnRight"), ("SpeedUp", "SlowDown"),
             ("LaneChangeLeft", "LaneChangeRight"))
LANE_TOKENS = ("LaneKeep", "LaneChangeLeft", "LaneChangeRight")
#: Word families for ``SyntheticConfig(chain="families")``, in tie order. Within a family
#: there is one label per step, except interaction, where Follow and Yield segments may
#: overlap: that family's chain keeps one of them (the paper's rule, inside the family).
FAMILIES = (("MoveFast", "MoveSlow", "Stop"), ("SpeedUp", "SlowDown"), ("TurnLeft", "TurnRight"),
            LANE_TOKENS, ("Follow", "Yield"))
CHAINS = ("paper", "families")
YIELD_FORKS = ("stop", "every", "any")  # SyntheticConfig.yield_fork
#: family index of each segment token code (code 0, no token, never reaches the chain)
_FAMILY_OF = np.array([next((f for f, toks in enumerate(FAMILIES) if t in toks), 0)
                       for t in SEGMENT_TOKENS], np.int64)

#: Reasons an agent gets no description (index = code).
REASONS = ("described", "too_short", "not_at_t0", "static", "oscillating", "no_tokens")


@dataclass(frozen=True)
class SyntheticConfig:
    """Thresholds of the filters. Units in the field names' comments; the paper's values
    were per step at 10 Hz (noted as "paper:")."""

    # -- which trajectories get a description
    min_valid_fraction: float = 0.5  # of the window's steps
    min_displacement: float = 5.0  # m, first to last valid point
    max_reversals: int = 2  # left<->right or up<->down switches allowed in the future
    # -- speed (m/s); paper: 1.0 and 0.05 m/step
    fast_speed: float = 10.0
    slow_speed: float = 0.5
    speed_smooth: float = 0.3  # s; centred moving average of the speed before classes
    fast_hysteresis: float = 1.0  # m/s; MoveFast holds down to fast_speed - this
    stop_hysteresis: float = 0.2  # m/s; Stop holds up to slow_speed + this
    # -- acceleration (m/s^2, s); paper: 0.04 m/step^2 = 4 m/s^2, 5 steps, std 0.04
    accel: float = 4.0
    accel_window: float = 0.5
    accel_std: float = 4.0
    # -- turns (deg/s, s, deg); paper: 2 deg/step = 20 deg/s, 5 steps, std 10 deg/step
    turn_rate: float = 17.0  # paper: 20; with a 0.7 s window (paper: 0.5 s) so the slow
    turn_window: float = 0.7  # turns of buses, trucks and vehicles pulling away from a
    #   stop line (13-18 deg/s held for seconds) count; see the README for the trade
    turn_std: float = 400.0  # paper: 10 deg/step = 100 deg/s; looser because SUMO's
    #   junction polylines make the heading rate spiky (the net-angle rule guards noise)
    turn_min_angle: float = 22.0  # deg; a turn segment must change the heading this much
    edge_window: float = 0.3  # s; shortest window accepted where the trajectory's end cuts
    #   one (turns, acceleration); 0: full windows only, as the official code
    heading_min_speed: float = 1.0  # m/s; slower steps keep the previous heading
    # -- lanes (m, s); paper: 0.3 m tie, 2 m skip, 5-step windows, max 2 lanes per window
    use_lanes: bool = True
    lane_tie: float = 0.3
    lane_max_dist: float = 2.0
    lane_window: float = 0.5
    lane_window_max_lanes: int = 2
    lane_change_end_offset: float = 1.4  # m; a change under way at the trajectory's end
    #   (0: only completed centreline switches, as the official code)
    # -- follow (m, deg, s)
    follow_max_gap: float = 50.0
    follow_min_gap: float = 2.0  # m between centres (not side by side)
    follow_max_heading_diff: float = 45.0
    follow_lateral: float = 1.5  # m; how near the target's path (or, without a map, its
    #   heading line) the other agent must be
    follow_min_duration: float = 1.0  # paper: more than 10 points at 10 Hz
    follow_successor_depth: int = 2  # lanes past the target's last one that count as its path
    # -- yield (m, s, m/s)
    yield_buffer: float = 0.5
    yield_time_gap: float = 1.0
    yield_prefix: float = 5.0
    yield_initial_distance: float = 5.0
    yield_slow_window: float = 3.0  # seconds before the target reaches the meeting area
    yield_min_slowdown: float = 1.0  # m/s speed drop within that window ...
    yield_stop_speed: float = 0.5  # ... or a minimum speed below this
    yield_wait_lag: float = 3.0  # s; the target's least speed on that approach (its first
    #   step within yield_stop_speed of it) comes at most this long after the other reaches
    #   the shared area: it waits for the other rather than slowing for its own turn (100 s,
    #   longer than any gap between the two arrivals, turns the test off)
    yield_other_moving: float = 1.0  # s; an other agent that reaches the shared area only
    #   on its extension (past its last observed step) must have moved at yield_stop_speed
    #   or faster on average over its last this many observed seconds: two vehicles
    #   standing at a red light are no yield yet (0 turns the test off)
    yield_time_step: float = 0.2  # s; paths are compared at this resolution (>= dt)
    yield_extend: float = 20.0  # m; paths extended along junction lanes beyond the window
    yield_extend_speed: float = 2.0  # m/s; least speed assumed on those extensions
    yield_extend_spacing: float = 3.0  # m between points of an extension
    yield_fork: str = "any"  # at a fork ahead: "stop" the path there, or extend it along
    #   every way on and say Yield if the target yields on "any" one (or on "every" one)
    yield_lane_heading: float = 45.0  # deg; an extension starts on a lane running within
    #   this of the agent's heading (inside junctions the nearest lane often does not)
    # -- the description
    chain: str = "paper"  # "paper": one greedy non-overlapping chain over all segments
    #   (concurrent segments: one is kept, chosen at random); "families": one such chain per
    #   word family (speed, acceleration, turn, lane, interaction), merged in order of start
    #   (ties: that family order), so concurrent words are all kept (see FAMILIES)
    max_tokens: int = 8  # content tokens (M = max_tokens + 2 slots with <bos>, <eos>)
    max_agents: int = 4  # agents a description can refer to (select_agents)
    chunk_scenes: int = 512  # scenes per vectorised chunk (bounds memory; larger is not
    #   faster: temporaries stay in cache and forked workers reuse their pages)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            # the type of the default ("false" from a JSON file is truthy; "5" no number);
            # numpy scalars are taken, as the Python value
            want = type(f.default)
            flag = isinstance(v, (bool, np.bool_))
            ok = flag if want is bool else not flag and isinstance(
                v, {float: numbers.Real, int: numbers.Integral}.get(want, want))
            if not ok:
                kind = {bool: "true or false", int: "an integer", float: "a number",
                        str: "a string"}.get(want, want.__name__)
                raise ValueError(f"SyntheticConfig.{f.name} must be {kind}, got {v!r}")
            if type(v) is not want:
                v = want(v)
                object.__setattr__(self, f.name, v)
            if isinstance(v, bool):
                continue
            if isinstance(v, (int, float)) and (not math.isfinite(v) or v < 0):
                raise ValueError(f"SyntheticConfig.{f.name} must be finite and >= 0, got {v}")
        for name in ("accel_window", "turn_window", "lane_window", "yield_time_step"):
            if getattr(self, name) <= 0:
                raise ValueError(f"SyntheticConfig.{name} must be > 0")
        if self.max_tokens < 1 or self.max_agents < 1 or self.chunk_scenes < 1:
            raise ValueError("SyntheticConfig: max_tokens, max_agents, chunk_scenes must be >= 1")
        if not 0 <= self.min_valid_fraction <= 1:
            raise ValueError("SyntheticConfig.min_valid_fraction must be in [0, 1]")
        if self.chain not in CHAINS:
            raise ValueError(f"SyntheticConfig.chain must be one of {CHAINS}, got {self.chain!r}")
        if self.yield_fork not in YIELD_FORKS:
            raise ValueError(f"SyntheticConfig.yield_fork must be one of {YIELD_FORKS}, "
                             f"got {self.yield_fork!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SyntheticConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"SyntheticConfig: unknown settings {unknown}")
        return cls(**d)


def window_steps(seconds: float, dt: float) -> int:
    """A duration in steps at ``dt`` (at least 1)."""
    return max(1, int(round(seconds / dt)))


# ============================================================================ results
@dataclass
class Annotation:
    """What :func:`annotate` returns.

    ``descriptions[s][a]``: content tokens of agent ``a`` of scene ``s`` (all scene agents).
    ``reasons[s][a]``: index into :data:`REASONS`. ``has_map[s]``: the scene has lanes (and
    ``use_lanes``). ``segments[s][a]`` (when asked): the future segments of every filter,
    before the chain, as ``(token, start, end, ref)`` with ``ref`` the other agent's scene
    index (-1 for none) and steps in the window (t = 0 is ``n_past - 1``); references to
    agents outside the selection are kept here.
    """

    descriptions: list[list[list[str]]]
    reasons: list[list[int]]
    has_map: list[bool]
    segments: list[list[list[tuple[str, int, int, int]]]] | None = None

    def stats(self) -> dict[str, Any]:
        return description_stats(self.descriptions, self.has_map, self.reasons)


def description_stats(descriptions: Sequence[Sequence[Sequence[str]]],
                      has_map: Sequence[bool] | None = None,
                      reasons: Sequence[Sequence[int]] | None = None) -> dict[str, Any]:
    """The paper's dataset table over per-scene, per-agent token lists.

    ``trajectories``: agents; ``with_description``: agents with at least one token;
    ``referring_to_agents``: descriptions with an ``Agent#k``; ``avg_tokens``: content tokens
    per description (over agents with one); ``vocab_size``: the 16 words (specials excluded);
    ``token_counts``: occurrences of each word.
    """
    counts = {w: 0 for w in SYNTHETIC_WORDS}
    n = with_d = refer = tokens = 0
    unknown: dict[str, int] = {}
    for scene in descriptions:
        for toks in scene:
            n += 1
            if not toks:
                continue
            with_d += 1
            tokens += len(toks)
            ref = False
            for t in toks:
                if t in counts:
                    counts[t] += 1
                else:
                    unknown[t] = unknown.get(t, 0) + 1
                ref |= t in AGENT_TOKENS
            refer += ref
    out: dict[str, Any] = {
        "scenes": len(descriptions),
        "trajectories": n,
        "with_description": with_d,
        "referring_to_agents": refer,
        "avg_tokens": round(tokens / with_d, 4) if with_d else 0.0,
        "vocab_size": len(SYNTHETIC_WORDS),
        "token_counts": counts,
    }
    if unknown:
        out["unknown_tokens"] = unknown
    if has_map is not None:
        out["scenes_without_map"] = int(sum(not m for m in has_map))
        out["trajectories_without_map"] = int(sum(len(d) for d, m in zip(descriptions, has_map)
                                                  if not m))
        out["lane_tokens"] = ("produced" if any(has_map) else
                              "not produced: no scene has a map")
    if reasons is not None:
        rc = {r: 0 for r in REASONS}
        for scene in reasons:
            for r in scene:
                rc[REASONS[r]] += 1
        out["reasons"] = rc
    return out


# ============================================================================ public API
def describe(scenes: Sequence[Scene] | Iterable[Scene], config: SyntheticConfig | None = None,
             seed: int = 0, workers: int = 1) -> list[list[list[str]]]:
    """Per scene, per scene agent (all of them), the description's content tokens."""
    return annotate(scenes, config, seed, workers=workers).descriptions


_FORK_STATE: tuple | None = None  # what forked workers read (set only around a pool)


#: most scenes per chunk inside a forked worker. 128 had been chosen for fewer first-touch
#: page faults (11k instead of 15.6k per 512-scene part); the smaller chunks cost more (about
#: 8% per scene: per-chunk overheads) than those faults save: with the default 512 the
#: workers and this process take about as long for equal shares (3-7% more trajectories per
#: CPU second of both processes on the bench's scenes)
_FORK_SUBCHUNK = 512


#: fewest trajectories a share must hold for ``workers`` to fork. A pool costs tens of ms,
#: more as this process grows; ``python bench/share_size.py`` (two runs, bench/README.md)
#: found 2 workers slower than one process up to 414 trajectories in all, on SUMO and real
#: scenes alike, and 0.75-1.28x from 664 to 1,923. The old rule, at least 64 scenes a
#: share, forked from 65 scenes (about 160 SUMO trajectories)
_SHARE_AGENTS = 512


def _split_by_agents(idx: list[int], n_agents: list[int], w: int) -> list[list[int]]:
    """Consecutive parts of ``idx``: as many as ``w``, fewer where a part would hold under
    ``_SHARE_AGENTS`` agents, each cut where the running count of agents comes nearest to
    an equal share; a part left under ``_SHARE_AGENTS`` (by lumpy scenes) joins its
    smaller neighbour."""
    c = np.cumsum(np.asarray(n_agents, np.int64))
    total = int(c[-1]) if len(c) else 0
    k = max(1, min(w, total // _SHARE_AGENTS))
    cuts = [int(np.argmin(np.abs(c - total * p / k))) + 1 for p in range(1, k)]
    edges = sorted(set([0, *cuts, len(idx)]))
    while len(edges) > 2:
        size = [int(c[b - 1]) - (int(c[a - 1]) if a else 0) for a, b in zip(edges, edges[1:])]
        q = int(np.argmin(size))
        if size[q] >= _SHARE_AGENTS:
            break
        # drop the cut between part q and its smaller neighbour
        left = q > 0 and (q == len(size) - 1 or size[q - 1] <= size[q + 1])
        del edges[q if left else q + 1]
    return [idx[a:b] for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _label_part(scenes, part: list[int], cfg: SyntheticConfig, seed: int, want: bool,
                size: int):
    """Label the scenes ``part`` (one (T, n_past, dt) group) in chunks of ``size``; the
    labels do not depend on the chunking."""
    d: list = []
    r: list = []
    sg: list | None = [] if want else None
    for k in range(0, len(part), size):
        d_, r_, sg_ = _annotate_chunk([scenes[i] for i in part[k: k + size]], cfg, seed, want)
        d += d_
        r += r_
        if sg is not None:
            sg += sg_
    return d, r, sg


def _fork_job(part: list[int]):
    """One share, in a forked worker, in chunks of at most ``_FORK_SUBCHUNK`` scenes (a forked
    process pays a page fault for every page it writes first: its working set is one
    chunk's temporaries, reused by the next chunk)."""
    scenes, cfg, seed, want = _FORK_STATE  # type: ignore[misc]
    return _label_part(scenes, part, cfg, seed, want, min(cfg.chunk_scenes, _FORK_SUBCHUNK))


def annotate(scenes: Sequence[Scene] | Iterable[Scene], config: SyntheticConfig | None = None,
             seed: int = 0, return_segments: bool = False, workers: int = 1) -> Annotation:
    """Run every filter and the chain over ``scenes``; see :class:`Annotation`.

    ``workers > 1`` splits each group of scenes into that many shares of near-equal
    trajectories: this process labels one while forked processes label the others (POSIX;
    elsewhere, or for fewer than ``_SHARE_AGENTS`` trajectories a share, it all runs here).
    The result does not depend on ``workers``.
    """
    global _FORK_STATE
    cfg = config or SyntheticConfig()
    scenes = list(scenes)
    desc: list[Any] = [None] * len(scenes)
    reasons: list[Any] = [None] * len(scenes)
    has_map = [bool(cfg.use_lanes and s.lanes) for s in scenes]
    segs: list[Any] | None = [None] * len(scenes) if return_segments else None
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(scenes):
        groups.setdefault((s.n_steps, s.n_past, round(s.dt, 9)), []).append(i)
    import multiprocessing as mp

    w = max(1, workers) if "fork" in mp.get_all_start_methods() else 1
    shares = []  # each group split into w parts of near-equal agents, at least _SHARE_AGENTS
    for idx in groups.values():
        shares += _split_by_agents(idx, [scenes[i].n_agents for i in idx], w)
    # fork only where two shares or more are worth it (groups of other time bases give
    # shares of their own, however small)
    if w > 1 and sum(sum(scenes[i].n_agents for i in sh) >= _SHARE_AGENTS
                     for sh in shares) > 1:
        w = min(w, len(shares))
        mine = list(range(0, len(shares), w))
        theirs = [k for k in range(len(shares)) if k % w]
        _FORK_STATE = (scenes, cfg, seed, return_segments)
        results: list[Any] = [None] * len(shares)
        try:
            with mp.get_context("fork").Pool(w - 1) as pool:
                pending = pool.map_async(_fork_job, [shares[k] for k in theirs], chunksize=1)
                for k in mine:
                    results[k] = _label_part(scenes, shares[k], cfg, seed, return_segments,
                                             cfg.chunk_scenes)
                for k, r in zip(theirs, pending.get()):
                    results[k] = r
        finally:
            _FORK_STATE = None
    else:
        results = [_label_part(scenes, part, cfg, seed, return_segments, cfg.chunk_scenes)
                   for part in shares]
    for part, (d, r, sg) in zip(shares, results):
        for j, i in enumerate(part):
            desc[i] = d[j]
            reasons[i] = r[j]
            if segs is not None:
                segs[i] = sg[j]
    return Annotation(desc, reasons, has_map, segs)


_DS_STATE: tuple | None = None  # what forked dataset workers read (set only around a pool)


def _label_rows(ds, rows: tuple[int, int], cfg: SyntheticConfig, seed: int):
    ann = annotate(ds.scenes(range(*rows)), cfg, seed)
    return ann.descriptions, ann.reasons, ann.has_map


def _dataset_job(rows: tuple[int, int]):
    """Read rows ``[a, b)`` of the dataset and label them, in a forked worker."""
    ds, cfg, seed = _DS_STATE  # type: ignore[misc]
    with gc_paused():
        return _label_rows(ds, rows, cfg, seed)


#: fewest trajectories per worker for which ``annotate_dataset`` forks: its workers read
#: their rows too, so a pool pays for itself at smaller shares than in :func:`annotate`
#: (``python bench/share_size.py --dataset``; see bench/README.md)
_DS_SHARE_AGENTS = 1024


def _dataset_agents(ds) -> int | None:
    """Trajectories in a dataset (its ``n_agents`` column), or None for an object without
    columns (a :class:`nlcap.data.SceneDataset` always has that one)."""
    column = getattr(ds, "column", None)
    if column is None:
        return None
    return int(np.sum(np.asarray(column("n_agents"), np.int64)))


def annotate_dataset(ds, config: SyntheticConfig | None = None, seed: int = 0,
                     workers: int = 1, batch: int = 2048, progress=None) -> Annotation:
    """:func:`annotate` of every scene of a :class:`nlcap.data.SceneDataset`, read and
    labelled ``batch`` rows at a time (memory: a batch of scenes per process; with workers,
    the batches are made equal, a whole number for each worker, and no larger than
    ``batch``).

    With ``workers > 1`` (POSIX fork), forked processes each read their batches from the
    memory-mapped table and label them, so reading is parallel too (for ``nlcap annotate``
    it takes longer than labelling); only as many as get ``_DS_SHARE_AGENTS`` trajectories
    each (by the dataset's ``n_agents`` column, where it has one), else it all runs here.
    The result does not depend on ``workers`` or ``batch``. ``progress(done_scenes)`` is
    called after each batch. A scene that cannot be read raises the dataset's error (it
    names the dataset, the row and the scene)."""
    global _DS_STATE
    cfg = config or SyntheticConfig()
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    n = len(ds)
    import multiprocessing as mp

    w = max(1, workers) if "fork" in mp.get_all_start_methods() else 1
    if w > 1:  # fork only where each worker gets _DS_SHARE_AGENTS trajectories or more
        agents = _dataset_agents(ds)
        if agents is not None:
            w = max(1, min(w, agents // _DS_SHARE_AGENTS))
    if w > 1 and n > 1:  # equal batches, a whole number per worker
        k = -(-n // batch)
        batch = -(-n // (-(-k // w) * w))
    ranges = [(k, min(n, k + batch)) for k in range(0, n, batch)]
    w = min(w, len(ranges))
    out = Annotation([], [], [])

    def add(part):
        d, r, h = part
        out.descriptions.extend(d)
        out.reasons.extend(r)
        out.has_map.extend(h)
        if progress is not None:
            progress(len(out.descriptions))

    with gc_paused():
        if w <= 1:
            for rows in ranges:
                add(_label_rows(ds, rows, cfg, seed))
            return out
        _DS_STATE = (ds, cfg, seed)
        try:
            with mp.get_context("fork").Pool(w) as pool:
                for part in pool.imap(_dataset_job, ranges, chunksize=1):  # in order
                    add(part)
        finally:
            _DS_STATE = None
    return out


def description_ids(scene: Scene, descriptions: Sequence[Sequence[str]], vocab,
                    max_agents: int = 4, max_len: int = 10) -> np.ndarray:
    """``[len(select_agents(scene)), max_len]`` token ids in slot order (what
    :func:`nlcap.data.collate` takes): ``<bos> tokens <eos> <pad>...``; all ``<pad>`` for an
    agent without a description. ``descriptions``: the scene's row of the column (all agents).
    """
    from ..data import select_agents

    if len(descriptions) != scene.n_agents:
        raise ValueError(f"scene {scene.scenario_id!r}: {len(descriptions)} descriptions for "
                         f"{scene.n_agents} agents")
    sel = select_agents(scene, max_agents)
    out = np.full((len(sel), max_len), vocab.pad_id, np.int64)
    for k, a in enumerate(sel):
        toks = list(descriptions[a])
        if toks:
            out[k] = vocab.encode(toks, max_len=max_len)
    return out


# ============================================================================ helpers
def _wmean_std(x: np.ndarray, ok: np.ndarray, w: int, edge: int | None = None):
    """Means / stds of ``x`` over the ``w`` steps before each step and the ``w`` from it.

    ``x, ok``: ``[N, T]``. Returns (mean_before, std_before, mean_after, std_after, full)
    where ``full`` marks steps whose windows hold ``w`` valid steps each, or, where the end of
    the array cuts a window short, at least ``edge`` (default ``w``) valid steps.
    """
    n, t = x.shape
    edge = w if edge is None else max(1, min(edge, w))
    xv = np.where(ok, x, 0.0).astype(np.float64)
    c1 = np.zeros((n, t + 1))
    c2 = np.zeros((n, t + 1))
    cb = np.zeros((n, t + 1), np.int32)
    np.cumsum(xv, axis=1, out=c1[:, 1:])
    np.cumsum(xv * xv, axis=1, out=c2[:, 1:])
    np.cumsum(ok, axis=1, out=cb[:, 1:])
    steps = np.arange(t)
    lo_c = np.clip(steps - w, 0, t)
    hi_c = np.clip(steps + w, 0, t)
    need_b = np.where(steps - w >= 0, w, edge)[None, :]
    need_a = np.where(steps + w <= t, w, edge)[None, :]

    def stats(before, need):
        a, b = (lo_c, steps) if before else (steps, hi_c)  # the windows' ends per step
        # c[:, b] - c[:, a] by slices, without gathers
        s1, s2, cnt = (_win_diff(c, w, before) for c in (c1, c2, cb))
        span = (b - a)[None, :]
        m = s1 / np.maximum(cnt, 1)
        var = np.maximum(s2 / np.maximum(cnt, 1) - m * m, 0.0)
        return m, np.sqrt(var), (cnt == span) & (cnt >= need)

    ma, sa, oka = stats(False, need_a)
    if w >= t:
        mb, sb, okb = stats(True, need_b)
        return mb, sb, ma, sa, okb & oka
    # the window before step s >= w is the one after step s - w (the same subtraction of
    # the same prefix sums, the same span and need): those statistics, shifted, bit for
    # bit; only the first w steps' windows (cut by the start) are computed here
    s1, s2, cnt = (np.subtract(c[:, :w], c[:, :1]) for c in (c1, c2, cb))
    m0 = s1 / np.maximum(cnt, 1)
    var0 = np.maximum(s2 / np.maximum(cnt, 1) - m0 * m0, 0.0)
    mb = np.empty_like(ma)
    sb = np.empty_like(sa)
    okb = np.empty_like(oka)
    mb[:, :w], mb[:, w:] = m0, ma[:, :t - w]
    sb[:, :w], sb[:, w:] = np.sqrt(var0), sa[:, :t - w]
    okb[:, :w] = (cnt == steps[None, :w]) & (cnt >= need_b[:, :w])
    okb[:, w:] = oka[:, :t - w]
    return mb, sb, ma, sa, okb & oka


def _win_diff(c: np.ndarray, w: int, before: bool) -> np.ndarray:
    """``c[:, b] - c[:, a]`` for prefix sums ``c [n, t + 1]`` and each step's window: the
    ``w`` steps before it (``a = max(s - w, 0), b = s``) or from it (``a = s,
    b = min(s + w, t)``); the same subtractions, on slices."""
    t = c.shape[1] - 1
    out = np.empty((c.shape[0], t), c.dtype)
    if before:
        k = min(w, t)  # steps whose window starts at 0
        np.subtract(c[:, :k], c[:, :1], out=out[:, :k])
        np.subtract(c[:, k:t], c[:, :t - k], out=out[:, k:])
    else:
        k = max(min(t - w + 1, t), 0)  # steps whose window ends inside (s + w <= t)
        np.subtract(c[:, w:w + k], c[:, :k], out=out[:, :k])
        np.subtract(c[:, t:t + 1], c[:, k:t], out=out[:, k:])
    return out


def _window_label(x, ok, w, thr, std_max, pos_code, neg_code, edge=None):
    """Codes for the two-window rule (both means >= thr / <= -thr; std gate closes)."""
    mb, sb, ma, sa, full = _wmean_std(x, ok, w, edge)
    lab = np.zeros(x.shape, np.int8)
    gated = (sb > std_max) | (sa > std_max)
    lab[(mb >= thr) & (ma >= thr)] = pos_code
    lab[(mb <= -thr) & (ma <= -thr)] = neg_code
    lab[gated | ~full] = 0
    return lab


def _smooth(x: np.ndarray, ok: np.ndarray, w: int) -> np.ndarray:
    """Centred moving average over ``w`` steps (valid steps only); ``w <= 1`` is identity."""
    if w <= 1:
        return x
    n, t = x.shape
    c = np.zeros((n, t + 1))
    cn = np.zeros((n, t + 1))
    np.cumsum(np.where(ok, x, 0.0), axis=1, out=c[:, 1:])
    np.cumsum(ok, axis=1, out=cn[:, 1:])
    lo = np.clip(np.arange(t) - w // 2, 0, t)
    hi = np.clip(np.arange(t) - w // 2 + w, 0, t)
    cnt = cn[:, hi] - cn[:, lo]
    return np.where(cnt > 0, (c[:, hi] - c[:, lo]) / np.maximum(cnt, 1), x).astype(x.dtype)


def _speed_classes(speed: np.ndarray, ok: np.ndarray, cfg: SyntheticConfig) -> np.ndarray:
    """MoveFast / MoveSlow / Stop per step with hysteresis: MoveFast holds down to
    ``fast_speed - fast_hysteresis``; Stop holds up to ``slow_speed + stop_hysteresis``
    (noisy tracks near a threshold do not flap between classes)."""
    F, S, X = TOK["MoveFast"], TOK["MoveSlow"], TOK["Stop"]
    raw = np.where(speed >= cfg.fast_speed, F, np.where(speed >= cfg.slow_speed, S, X))
    out = np.zeros(speed.shape, np.int8)
    state = np.where(ok[:, 0], raw[:, 0], 0)
    out[:, 0] = state
    hold_f = cfg.fast_speed - cfg.fast_hysteresis
    hold_x = cfg.slow_speed + cfg.stop_hysteresis
    for t in range(1, speed.shape[1]):
        v = speed[:, t]
        new = raw[:, t].copy()
        new[(state == F) & (v >= hold_f)] = F
        new[(state == X) & (v < hold_x) & (v >= cfg.slow_speed)] = X
        state = np.where(ok[:, t], new, 0)
        out[:, t] = state
    return out


def _ffill_skips(lab: np.ndarray) -> np.ndarray:
    """Replace -1 (skipped) by the last non-skipped label of the row (0 before any)."""
    n, t = lab.shape
    idx = np.where(lab >= 0, np.arange(t)[None, :], -1)
    np.maximum.accumulate(idx, axis=1, out=idx)
    out = np.take_along_axis(lab, np.maximum(idx, 0), axis=1)
    out[idx < 0] = 0
    return out


def _runs(lab: np.ndarray):
    """Runs of equal non-zero labels: (row, start, end, label), row-major order."""
    n, t = lab.shape
    nz = lab != 0
    st = nz.copy()
    st[:, 1:] &= lab[:, 1:] != lab[:, :-1]
    en = nz.copy()
    en[:, :-1] &= lab[:, :-1] != lab[:, 1:]
    rs, cs = np.nonzero(st)
    _, ce = np.nonzero(en)
    return rs, cs, ce, lab[rs, cs]


def _unique(x: np.ndarray) -> np.ndarray:
    """``np.unique(x)`` (sorted distinct values) of an integer array, by a sort: numpy 2's
    hash-based unique takes about four times as long on these sizes."""
    s = np.sort(x)
    return s[np.concatenate([[True], s[1:] != s[:-1]])] if len(s) else s


def _cross_groups(gl: np.ndarray, gr: np.ndarray, n_groups: int):
    """All (left, right) index pairs with the same group id. ``gr`` must be sorted."""
    cr = np.bincount(gr, minlength=n_groups)
    off = np.concatenate([[0], np.cumsum(cr)])
    rep = cr[gl]
    total = int(rep.sum())
    left = np.repeat(np.arange(len(gl)), rep)
    start = np.cumsum(rep) - rep
    within = np.arange(total) - np.repeat(start, rep)
    right = off[gl][left] + within
    return left, right


def _candidate_segments(agent_scene: np.ndarray, abox, lane_scene: np.ndarray,
                        npts: np.ndarray, pts: np.ndarray, sbox, n_scenes: int):
    """(agent, segment) pairs of one scene whose boxes overlap, sorted by agent, then
    segment: exactly the pairs of ``_cross_groups(agent_scene, segment_scene)`` that pass
    the box test, found through the lanes' boxes first. A segment's box lies inside its
    lane's, so only the segments of lanes whose box meets the agent's are tested: on maps
    of long, densely sampled lanes (WOMD, nuScenes) most of a scene's segments are never
    paired with most of its agents.

    ``abox``: the agents' (x0, x1, y0, y1); ``npts [L]`` points per lane, ``pts`` the lanes'
    points in order (finite: ``Lane`` refuses others), of the dtype the segments' boxes
    ``sbox`` were taken from (segments in point order, ``npts - 1`` per lane)."""
    bx0, bx1, by0, by1 = abox
    sx0, sx1, sy0, sy1 = sbox
    nseg = np.maximum(npts - 1, 0)
    seg_off = np.cumsum(nseg) - nseg
    has = np.nonzero(npts > 0)[0]
    if len(has) == 0 or len(agent_scene) == 0:
        e = np.zeros(0, np.int64)
        return e, e
    start = (np.cumsum(npts) - npts)[has]
    lx0 = np.full(len(npts), np.inf, pts.dtype)
    lx1, ly0, ly1 = -lx0.copy(), lx0.copy(), -lx0.copy()
    lx0[has] = np.minimum.reduceat(pts[:, 0], start)
    lx1[has] = np.maximum.reduceat(pts[:, 0], start)
    ly0[has] = np.minimum.reduceat(pts[:, 1], start)
    ly1[has] = np.maximum.reduceat(pts[:, 1], start)
    lanes = np.nonzero(nseg > 0)[0]
    la, lr = _cross_groups(agent_scene, lane_scene[lanes], n_scenes)
    lr = lanes[lr]
    ok = (lx1[lr] >= bx0[la]) & (lx0[lr] <= bx1[la]) & (ly1[lr] >= by0[la]) & (ly0[lr] <= by1[la])
    la, lr = la[ok], lr[ok]
    cnt = nseg[lr]
    li = np.repeat(la, cnt)
    ri = np.repeat(seg_off[lr] - (np.cumsum(cnt) - cnt), cnt) + np.arange(int(cnt.sum()))
    ok = (sx1[ri] >= bx0[li]) & (sx0[ri] <= bx1[li]) & (sy1[ri] >= by0[li]) & (sy0[ri] <= by1[li])
    return li[ok], ri[ok]


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser (uint64, wrapping)."""
    x = np.array(x, dtype=np.uint64, ndmin=1)
    x ^= x >> np.uint64(30)
    x *= np.uint64(0xBF58476D1CE4E5B9)
    x ^= x >> np.uint64(27)
    x *= np.uint64(0x94D049BB133111EB)
    x ^= x >> np.uint64(31)
    return x


def _scene_key(scene: Scene) -> int:
    h = hashlib.blake2b(f"{scene.source}\0{scene.scenario_id}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little")


def _wrap_deg(a):
    return (a + 180.0) % 360.0 - 180.0


def _scene_links(scenes) -> np.ndarray:
    """Per scene: does any lane carry a left / right neighbour link? (``any`` stops at the
    first such lane; the attribute reads and tests run in C: map / is_not)"""
    left, right = operator.attrgetter("left_neighbor"), operator.attrgetter("right_neighbor")

    def linked(side, lanes):
        return any(map(operator.is_not, map(side, lanes), itertools.repeat(None)))

    return np.array([linked(left, s.lanes) or linked(right, s.lanes) for s in scenes], bool)


def _point_seg(px, py, ax, ay, bx, by, want_side=True):
    """Distance and signed side (left of a->b positive) of points to segments (broadcast)."""
    ex = bx - ax
    ey = by - ay
    qx = px - ax
    qy = py - ay
    den = ex * ex + ey * ey
    den = np.where(den > 0, den, 1.0)
    u = np.clip((qx * ex + qy * ey) / den, 0.0, 1.0)
    dx = qx - u * ex
    dy = qy - u * ey
    d = np.sqrt(dx * dx + dy * dy)
    side = ex * qy - ey * qx if want_side else None
    return d, side


def _point_dist_rows(px: np.ndarray, py: np.ndarray, ax: np.ndarray, ay: np.ndarray,
                     bx: np.ndarray, by: np.ndarray, rows: int = 1024,
                     take: np.ndarray | None = None, valid: np.ndarray | None = None,
                     fill: float = 0.0) -> np.ndarray:
    """:func:`_point_seg`'s distance (bit for bit: the same float32 operations in the same
    order) of points ``px, py [P, T]`` to one segment per row (``ax ... by [P]``), in row
    blocks with reused buffers. With ``take [P]``, row ``r``'s points are ``px[take[r]]``
    (gathered a block at a time: no ``[P, T]`` copies of the points); with ``valid`` (rows
    as ``px``), steps where it is false get ``fill``."""
    P = len(ax)
    T = px.shape[1]
    out = np.empty((P, T), np.result_type(px, ax))
    ex_all = bx - ax
    ey_all = by - ay
    den_all = ex_all * ex_all + ey_all * ey_all
    den_all = np.where(den_all > 0, den_all, 1.0).astype(den_all.dtype)
    for r0 in range(0, P, rows):
        r1 = min(P, r0 + rows)
        ex, ey = ex_all[r0:r1, None], ey_all[r0:r1, None]
        if take is None:
            qx = px[r0:r1] - ax[r0:r1, None]
            qy = py[r0:r1] - ay[r0:r1, None]
        else:
            rr = take[r0:r1]
            qx = px[rr]
            qx -= ax[r0:r1, None]
            qy = py[rr]
            qy -= ay[r0:r1, None]
        u = qx * ex
        t = qy * ey
        u += t
        u /= den_all[r0:r1, None]
        np.clip(u, 0.0, 1.0, out=u)
        np.multiply(u, ex, out=t)
        np.subtract(qx, t, out=qx)  # dx
        np.multiply(u, ey, out=t)
        np.subtract(qy, t, out=qy)  # dy
        np.multiply(qx, qx, out=qx)
        np.multiply(qy, qy, out=qy)
        o = out[r0:r1]
        np.add(qx, qy, out=o)
        np.sqrt(o, out=o)
        if valid is not None:
            o[~(valid[r0:r1] if take is None else valid[rr])] = fill
    return out


# ============================================================================ chunk
class _Chunk:
    """Flat per-agent arrays of a chunk of scenes with equal (T, n_past, dt)."""

    def __init__(self, scenes: list[Scene], cfg: SyntheticConfig):
        self.scenes = scenes
        s0 = scenes[0]
        self.T, self.n_past, self.dt = s0.n_steps, s0.n_past, s0.dt
        self.t0 = self.n_past - 1
        na = np.fromiter((s.n_agents for s in scenes), np.int64, len(scenes))
        self.n_agents = na
        self.agent_off = np.concatenate([[0], np.cumsum(na)])
        self.scene_of = np.repeat(np.arange(len(scenes)), na)
        self.local = np.arange(int(na.sum())) - self.agent_off[self.scene_of]
        raw = np.concatenate([s.positions for s in scenes])  # [N, T, 2] f32
        self.valid = np.concatenate([s.valid for s in scenes])
        self.scene_heading = np.concatenate([s.heading for s in scenes])
        focal = np.fromiter((s.focal for s in scenes), np.int64, len(scenes))
        self.focal_flat = self.agent_off[:-1] + focal
        self.origin = raw[self.focal_flat, self.t0].astype(np.float64)  # [S, 2]
        self.pos = (raw - self.origin[self.scene_of][:, None, :].astype(np.float32))
        self.pos[~self.valid] = 0.0
        self.raw_t0 = raw[:, self.t0]
        self._select(cfg.max_agents)

    def _select(self, max_agents: int) -> None:
        """Slots of :func:`nlcap.data.select_agents`, vectorised (same order and ties)."""
        n = len(self.scene_of)
        f = self.focal_flat[self.scene_of]
        d = np.linalg.norm(self.raw_t0 - self.raw_t0[f], axis=-1)  # float32 like select_agents
        is_f = np.arange(n) == f
        cand = is_f | self.valid[:, self.t0]
        order = np.lexsort((self.local, d, ~is_f, ~cand, self.scene_of))
        rank = np.empty(n, np.int64)
        sc = self.scene_of[order]
        first = np.concatenate([[0], np.cumsum(self.n_agents)])[sc]
        rank[order] = np.arange(n) - first
        self.slot = np.where(cand & (rank < max_agents), rank, -1)


def _annotate_chunk(scenes: list[Scene], cfg: SyntheticConfig, seed: int, want_segments: bool):
    ch = _Chunk(scenes, cfg)
    T, t0, dt = ch.T, ch.t0, ch.dt
    N = len(ch.scene_of)
    pos, valid = ch.pos, ch.valid

    # ---------------------------------------------------------------- eligibility
    nvalid = valid.sum(1)
    first_i = np.argmax(valid, axis=1)
    last_i = T - 1 - np.argmax(valid[:, ::-1], axis=1)
    ar = np.arange(N)
    disp = np.linalg.norm(pos[ar, last_i] - pos[ar, first_i], axis=-1)
    reason = np.zeros(N, np.int8)
    reason[disp < cfg.min_displacement] = REASONS.index("static")
    reason[~valid[:, t0]] = REASONS.index("not_at_t0")
    reason[(nvalid < cfg.min_valid_fraction * T) | (nvalid < 2)] = REASONS.index("too_short")
    elig = reason == 0

    # ---------------------------------------------------------------- kinematics
    d = pos[:, 1:] - pos[:, :-1]
    dok = valid[:, 1:] & valid[:, :-1]
    dsq = d * d
    step = np.sqrt(dsq[..., 0] + dsq[..., 1])  # = (d * d).sum(-1), without a slow axis
    speed = np.empty((N, T), np.float32)
    speed[:, 1:] = step / dt
    speed[:, 0] = speed[:, 1]
    sok = np.empty((N, T), bool)
    sok[:, 1:] = dok
    sok[:, 0] = dok[:, 0]
    speed[~sok] = 0.0

    lab_speed = _speed_classes(_smooth(speed, sok, window_steps(cfg.speed_smooth, dt))
                               if cfg.speed_smooth > 0 else speed, sok, cfg)

    acc = np.empty((N, T), np.float32)
    acc[:, :-1] = (speed[:, 1:] - speed[:, :-1]) / dt
    acc[:, -1] = acc[:, -2]
    aok = np.empty((N, T), bool)
    aok[:, :-1] = sok[:, 1:] & sok[:, :-1]
    aok[:, -1] = aok[:, -2]
    edge = window_steps(cfg.edge_window, dt) if cfg.edge_window > 0 else None
    lab_acc = _window_label(acc, aok, window_steps(cfg.accel_window, dt), cfg.accel,
                            cfg.accel_std, TOK["SpeedUp"], TOK["SlowDown"], edge)

    # heading from the motion, held while slow; agents never moving fall back to the scene's
    yaw = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    moving = np.zeros((N, T), bool)
    moving[:, 1:] = dok & (step >= cfg.heading_min_speed * dt)
    hd = np.zeros((N, T), np.float32)
    hd[:, 1:] = yaw
    idx = np.where(moving, np.arange(T)[None, :], -1)
    np.maximum.accumulate(idx, axis=1, out=idx)
    first_mov = np.where(moving.any(1), np.argmax(moving, axis=1), -1)
    idx = np.where(idx >= 0, idx, first_mov[:, None])
    heading = np.where(idx >= 0, np.take_along_axis(hd, np.maximum(idx, 0), axis=1),
                       np.degrees(ch.scene_heading)).astype(np.float32)
    rate = np.empty((N, T), np.float32)
    rate[:, :-1] = _wrap_deg(heading[:, 1:] - heading[:, :-1]) / dt
    rate[:, -1] = rate[:, -2]
    lab_turn = _window_label(rate, aok, window_steps(cfg.turn_window, dt), cfg.turn_rate,
                             cfg.turn_std, TOK["TurnLeft"], TOK["TurnRight"], edge)

    # ---------------------------------------------------------------- lanes
    lane = _lanes(ch, cfg, elig, heading)

    # ---------------------------------------------------------------- collect segments
    seg_a, seg_s, seg_e, seg_t, seg_r = [], [], [], [], []

    def add_runs(lab):
        r, s, e, tk = _runs(lab)
        keep = elig[r]
        seg_a.append(r[keep])
        seg_s.append(s[keep] + t0)
        seg_e.append(e[keep] + t0)
        seg_t.append(tk[keep].astype(np.int16))
        seg_r.append(np.full(int(keep.sum()), -1, np.int64))

    add_runs(lab_speed[:, t0:])
    add_runs(lab_acc[:, t0:])
    if cfg.turn_min_angle > 0:  # a turn must change the heading by turn_min_angle overall
        r, st, en, tk = _runs(lab_turn)
        wt = window_steps(cfg.turn_window, dt)
        ur, rr = np.unique(r, return_inverse=True)  # rows unwrap independently
        hu = np.degrees(np.unwrap(np.radians(heading[ur].astype(np.float64)), axis=1))
        dh = hu[rr, np.minimum(en + wt, T - 1)] - hu[rr, np.maximum(st - wt, 0)]
        small = np.where(tk == TOK["TurnLeft"], dh < cfg.turn_min_angle, dh > -cfg.turn_min_angle)
        for a_, s_, e_ in zip(r[small], st[small], en[small]):
            lab_turn[a_, s_: e_ + 1] = 0
    add_runs(lab_turn[:, t0:])
    if lane is not None:
        add_runs(lane["label"])  # already from t0

    pairs = _pairs(ch, cfg, elig)
    if pairs is not None:
        for a, s, e, tk, r in (_follow(ch, cfg, pairs, heading, lane),
                               _yield(ch, cfg, pairs, speed, lane, heading=heading)):
            seg_a.append(a)
            seg_s.append(s)
            seg_e.append(e)
            seg_t.append(tk)
            seg_r.append(r)

    A = np.concatenate(seg_a)
    S = np.concatenate(seg_s)
    E = np.concatenate(seg_e)
    TK = np.concatenate(seg_t)
    R = np.concatenate(seg_r)
    keep = E > t0  # segments ending at or before t = 0 are dropped
    A, S, E, TK, R = A[keep], np.maximum(S[keep], t0), E[keep], TK[keep], R[keep]

    # ---------------------------------------------------------------- oscillation rule
    order = np.lexsort((S, A))
    A, S, E, TK, R = A[order], S[order], E[order], TK[order], R[order]
    for p, q in OPPOSITES:
        m = (TK == TOK[p]) | (TK == TOK[q])
        a_m, t_m = A[m], TK[m]
        if len(a_m) < 2:
            continue
        rev = (a_m[1:] == a_m[:-1]) & (t_m[1:] != t_m[:-1])
        cnt = np.bincount(a_m[1:][rev], minlength=N)
        osc = cnt > cfg.max_reversals
        reason[osc & elig] = REASONS.index("oscillating")
    elig2 = reason == 0

    segments_out = None
    if want_segments:
        segments_out = _segments_lists(ch, A, S, E, TK, R)

    # ---------------------------------------------------------------- the chain
    sel_slot = ch.slot
    ref_slot = np.where(R >= 0, sel_slot[np.where(R >= 0, ch.agent_off[ch.scene_of[A]] + R, 0)], -1)
    usable = elig2[A] & ((R < 0) | (ref_slot >= 0))
    A, S, E, TK, ref_slot = A[usable], S[usable], E[usable], TK[usable], ref_slot[usable]
    skey = np.fromiter((_scene_key(s) for s in scenes), np.uint64, len(scenes))
    h = (skey[ch.scene_of[A]] ^ _mix64(np.uint64(seed & 0xFFFFFFFFFFFFFFFF) + np.uint64(1)))
    h = _mix64(h ^ _mix64(ch.local[A].astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
                          + S.astype(np.uint64) * np.uint64(1000003)
                          + TK.astype(np.uint64) * np.uint64(7919)
                          + (ref_slot + 1).astype(np.uint64) * np.uint64(131)))
    words = np.where(ref_slot >= 0, 2, 1)
    if cfg.chain == "families":
        fam = _FAMILY_OF[TK]
        group = A.astype(np.int64) * len(FAMILIES) + fam
        order = np.lexsort((h, S, group))
        A, S, E, TK, ref_slot, words, group, fam = (x[order] for x in (
            A, S, E, TK, ref_slot, words, group, fam))
        # a chain takes segments that start after each other's end: at most T of them
        chosen = _greedy_chain(group, S, E, words, T, N * len(FAMILIES), None, T)
        # merge the family chains in order of start (ties: family order), then cap
        ci = np.nonzero(chosen)[0]
        ci = ci[np.lexsort((fam[ci], S[ci], A[ci]))]
        A, S, E, TK, ref_slot, words = (x[ci] for x in (A, S, E, TK, ref_slot, words))
        cum = np.cumsum(words)
        first = np.searchsorted(A, A, side="left")  # each agent's first row
        used = cum - cum[first] + words[first]  # the agent's words so far, this one included
        # an agent whose next token does not fit is full: that one and all later ones go
        first_over = np.full(N, len(A), np.int64)
        over = np.nonzero(used > cfg.max_tokens)[0]
        np.minimum.at(first_over, A[over], over)
        chosen = np.arange(len(A)) < first_over[A]
    else:
        order = np.lexsort((h, S, A))
        A, S, E, TK, ref_slot, words = (x[order] for x in (A, S, E, TK, ref_slot, words))
        chosen = _greedy_chain(A, S, E, words, cfg.max_tokens, N, cfg.max_tokens, T)

    ci = np.nonzero(chosen)[0]
    no_tok = elig2 & (np.bincount(A[ci], minlength=N) == 0)
    reason[no_tok] = REASONS.index("no_tokens")

    names = SEGMENT_TOKENS
    per_agent: list[list[str]] = [[] for _ in range(N)]
    for a, tk, rs in zip(A[ci].tolist(), TK[ci].tolist(), ref_slot[ci].tolist()):
        lst = per_agent[a]
        lst.append(names[tk])
        if rs >= 0:
            lst.append(AGENT_TOKENS[rs])
    off = ch.agent_off.tolist()
    desc = [per_agent[off[i]: off[i + 1]] for i in range(len(scenes))]
    reasons_l = reason.tolist()
    reasons = [reasons_l[off[i]: off[i + 1]] for i in range(len(scenes))]
    return desc, reasons, segments_out


def _greedy_chain(G, S, E, words, rounds: int, n_groups: int, cap: int | None, T: int
                  ) -> np.ndarray:
    """The paper's chain within each group (rows sorted by group, start, tie hash): take
    the first segment, then repeatedly the first one starting after the last chosen one
    ends. With ``cap``, a group stops at the first segment whose words do not fit."""
    chosen = np.zeros(len(G), bool)
    alive = np.ones(len(G), bool)
    last_end = np.full(n_groups, -1, np.int64)
    count = np.zeros(n_groups, np.int64)
    for _ in range(rounds):
        cand = alive & (S > last_end[G])
        ci = np.nonzero(cand)[0]
        if len(ci) == 0:
            break
        gc = G[ci]
        first = ci[np.concatenate([[True], gc[1:] != gc[:-1]])]
        fg = G[first]
        fits = (count[fg] + words[first] <= cap) if cap is not None else np.ones(len(first), bool)
        take = first[fits]
        chosen[take] = True
        last_end[G[take]] = E[take]
        count[G[take]] += words[take]
        last_end[fg[~fits]] = T + 1  # a full group's chain stops
        alive[first] = False
    return chosen


def _segments_lists(ch: _Chunk, A, S, E, TK, R):
    N = len(ch.scene_of)
    per: list[list[tuple[str, int, int, int]]] = [[] for _ in range(N)]
    for a, s, e, tk, r in zip(A.tolist(), S.tolist(), E.tolist(), TK.tolist(), R.tolist()):
        per[a].append((SEGMENT_TOKENS[tk], s, e, r))
    off = ch.agent_off.tolist()
    return [per[off[i]: off[i + 1]] for i in range(len(ch.scenes))]


def _seg_min(x: np.ndarray, start: np.ndarray, size: np.ndarray) -> np.ndarray:
    """``np.minimum.reduceat(x, start, axis=0)`` for groups of ``size >= 1`` rows (faster
    for many small groups: one pass per row rank within the groups)."""
    out = x[start]
    for k in range(1, int(size.max()) if len(size) else 1):
        g = np.nonzero(size > k)[0]
        out[g] = np.minimum(out[g], x[start[g] + k])
    return out


#: most (agent, segment) rows whose distances :func:`_group_min_dist` holds at once
_GROUP_ROWS = 4096


def _group_min_dist(px: np.ndarray, py: np.ndarray, sa: np.ndarray, sb: np.ndarray,
                    take: np.ndarray, valid: np.ndarray, fill: float, gstart: np.ndarray,
                    gsize: np.ndarray, side_of: np.ndarray | None = None):
    """Per group of consecutive (point row, segment) pairs, the least distance
    (:func:`_point_dist_rows`, bit for bit) over its segments at each step, ``D [G, T]``,
    and the signed offset there, ``Sd [G, T]``: that distance, positive where the point lies
    left of the nearest segment (of several equally near, the largest such value), only for
    the groups ``side_of`` marks (zeros elsewhere; None: none). Pair ``r`` is the points
    ``px, py [take[r]]`` against segment ``sa[r] -> sb[r]``; groups start at ``gstart`` and
    hold ``gsize >= 1`` pairs.

    Computed a block of whole groups at a time (about ``_GROUP_ROWS`` pairs): on densely
    sampled real maps the pairs' distances would take hundreds of megabytes for a chunk
    (WOMD: 1.04 million pairs of 91 steps for 160 scenes), the blocks stay in cache."""
    G, T = len(gstart), px.shape[1]
    dt = np.result_type(px, sa)
    D = np.empty((G, T), dt)
    Sd = np.zeros((G, T), dt)
    gend = gstart + gsize
    neg = -np.asarray(fill, dt)
    g0 = 0
    while g0 < G:
        r0 = int(gstart[g0])
        g1 = max(g0 + 1, int(np.searchsorted(gend, r0 + _GROUP_ROWS, side="right")))
        r1 = int(gend[g1 - 1])
        a, b, tk = sa[r0:r1], sb[r0:r1], take[r0:r1]
        d = _point_dist_rows(px, py, a[:, 0], a[:, 1], b[:, 0], b[:, 1], rows=r1 - r0,
                             take=tk, valid=valid, fill=fill)
        st, sz = gstart[g0:g1] - r0, gsize[g0:g1]
        # many small groups (short lanes): a pass per rank; few long ones: reduceat
        D[g0:g1] = _seg_min(d, st, sz) if sz.max() <= 4 else np.minimum.reduceat(d, st, axis=0)
        sg = None if side_of is None else np.nonzero(side_of[g0:g1])[0]
        if sg is not None and len(sg):
            gs = sz[sg]
            pr = (np.repeat(st[sg], gs) + np.arange(int(gs.sum()))
                  - np.repeat(np.cumsum(gs) - gs, gs))  # the rows of those groups
            ex = b[pr, 0][:, None] - a[pr, 0][:, None]
            ey = b[pr, 1][:, None] - a[pr, 1][:, None]
            qx = px[tk[pr]] - a[pr, 0][:, None]
            qy = py[tk[pr]] - a[pr, 1][:, None]
            side = ex * qy - ey * qx
            dp = d[pr]
            ismin = dp <= np.repeat(D[g0 + sg], gs, axis=0)
            Sd[g0 + sg] = np.maximum.reduceat(np.where(ismin, np.sign(side) * dp, neg),
                                              np.cumsum(gs) - gs, axis=0)
        g0 = g1
    return D, Sd


# ============================================================================ lanes
def _lanes(ch: _Chunk, cfg: SyntheticConfig, elig: np.ndarray, heading: np.ndarray):
    """Lane labels ``[N, T - t0]`` (from t = 0), nearest lane ids and lane columns, or None."""
    if not cfg.use_lanes:
        return None
    scenes = ch.scenes
    nl = np.fromiter((len(s.lanes) for s in scenes), np.int64, len(scenes))
    if nl.sum() == 0:
        return None
    T, t0, dt = ch.T, ch.t0, ch.dt
    w = window_steps(cfg.lane_window, dt)
    lo = 0  # the whole window: a step skipped at t = 0 carries the label from the past on
    Tl = T - lo
    # attribute reads over every lane of the chunk, in C (map / attrgetter)
    lanes = list(itertools.chain.from_iterable(map(operator.attrgetter("lanes"), scenes)))
    L = len(lanes)
    lane_scene = np.repeat(np.arange(len(scenes)), nl)
    cls = list(map(operator.attrgetter("centerline"), lanes))
    is_int = np.fromiter(map(operator.attrgetter("is_intersection"), lanes), bool, L)
    npts = np.fromiter(map(len, cls), np.int64, L)
    try:  # Lane keeps centerlines C-contiguous float32: their bytes joined are the points
        pts = np.frombuffer(b"".join(cls), np.float32)
    except (BufferError, TypeError):
        pts = None
    if pts is None or len(pts) != 2 * int(npts.sum()):
        pts = np.concatenate(cls)
    pts = pts.reshape(-1, 2).astype(np.float64)
    pt_lane = np.repeat(np.arange(len(lanes)), npts)
    pts = (pts - ch.origin[lane_scene[pt_lane]]).astype(np.float32)
    last_pt = np.cumsum(npts) - 1
    is_seg = np.ones(len(pts), bool)
    is_seg[last_pt] = False
    si = np.nonzero(is_seg)[0]
    sa, sb = pts[si], pts[si + 1]
    seg_lane = pt_lane[si]
    seg_scene = lane_scene[seg_lane]

    # agents that need lanes: eligible, in a scene with lanes
    ag = np.nonzero((elig | (ch.slot >= 0)) & (nl[ch.scene_of] > 0))[0]
    if len(ag) == 0:
        return None
    P = ch.pos[ag, lo:]
    V = ch.valid[ag, lo:]
    big = np.float32(1e9)
    # the first valid step too: Yield extends paths backwards from there
    fidx = np.argmax(ch.valid[ag], 1)
    pf = ch.pos[ag, fidx]
    px = np.concatenate([np.where(V, P[..., 0], np.nan), pf[:, :1]], 1)
    py = np.concatenate([np.where(V, P[..., 1], np.nan), pf[:, 1:]], 1)
    m = cfg.lane_max_dist + cfg.lane_tie + 0.5
    bx0, bx1 = np.nanmin(px, 1) - m, np.nanmax(px, 1) + m
    by0, by1 = np.nanmin(py, 1) - m, np.nanmax(py, 1) + m
    sx0, sx1 = np.minimum(sa[:, 0], sb[:, 0]), np.maximum(sa[:, 0], sb[:, 0])
    sy0, sy1 = np.minimum(sa[:, 1], sb[:, 1]), np.maximum(sa[:, 1], sb[:, 1])
    li, ri = _candidate_segments(ch.scene_of[ag], (bx0, bx1, by0, by1), lane_scene, npts,
                                 pts, (sx0, sx1, sy0, sy1), len(scenes))
    if len(li) == 0:
        return {"label": np.zeros((len(ch.scene_of), T - t0), np.int8), "row": None}
    # each agent's candidate segments (sorted by agent, then segment): _start_lanes' searches
    # near one of the agent's points are a subset of these
    pair_off = np.concatenate([[0], np.cumsum(np.bincount(li, minlength=len(ag)))])
    links = _scene_links(scenes)
    Px = np.where(V, P[..., 0], 0)
    Py = np.where(V, P[..., 1], 0)
    sar, sbr = sa[ri], sb[ri]
    # the nearest of the segments of each (agent, lane) per step; pairs are sorted by agent,
    # then segment
    gl = seg_lane[ri]
    newg = np.concatenate([[True], (li[1:] != li[:-1]) | (gl[1:] != gl[:-1])])
    gstart = np.nonzero(newg)[0]
    gsize = np.diff(np.append(gstart, len(li)))
    # and, on maps without neighbour links (a group's segments are of one lane, hence of
    # one scene), the signed offset (left positive) at the nearest segment
    D, Sd = _group_min_dist(Px, Py, sar, sbr, li, V, big, gstart, gsize,
                            side_of=~links[seg_scene[ri[gstart]]])
    df, _ = _point_seg(pf[li, 0], pf[li, 1], sar[:, 0], sar[:, 1], sbr[:, 0], sbr[:, 1], False)
    Dfirst = np.minimum.reduceat(df, gstart)
    g_agent = li[gstart]
    g_lane = gl[gstart]
    # per agent-step nearest distance; keep only lanes that are ever in the closest set
    astart = np.nonzero(np.concatenate([[True], g_agent[1:] != g_agent[:-1]]))[0]
    # nearest lane at the first valid step (within lane_max_dist)
    fmin = np.minimum.reduceat(Dfirst, astart)
    gidx = np.arange(len(Dfirst))
    isf = Dfirst <= np.repeat(fmin, np.diff(np.append(astart, len(Dfirst))))
    fg = np.minimum.reduceat(np.where(isf, gidx, len(gidx)), astart)
    near_first = np.full(len(ch.scene_of), -1, np.int64)
    okf = fmin <= cfg.lane_max_dist
    near_first[ag[g_agent[astart][okf]]] = g_lane[fg[okf]]
    asize = np.diff(np.append(astart, len(D)))
    dmin_g = np.repeat(_seg_min(D, astart, asize), asize, axis=0)
    ever = (((D < cfg.lane_tie) | (D <= dmin_g)) & (D < big)).any(1)
    if cfg.lane_change_end_offset > 0:  # neighbours at the last step (change under way)
        lvs = np.where(V.any(1), Tl - 1 - np.argmax(V[:, ::-1], 1), 0)
        ever |= D[np.arange(len(D)), lvs[g_agent]] <= cfg.lane_max_dist
    D, Sd, g_agent, g_lane = D[ever], Sd[ever], g_agent[ever], g_lane[ever]
    na = len(ag)
    cnt = np.bincount(g_agent, minlength=na)
    K = int(cnt.max()) if len(cnt) else 0
    if K == 0:
        return {"label": np.zeros((len(ch.scene_of), T - t0), np.int8), "row": None}
    col = np.arange(len(g_agent)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    colg = np.full((na, K), -1, np.int64)
    colg[g_agent, col] = g_lane
    graph = _LaneGraph(scenes, lanes, lane_scene, nl)
    lab = np.zeros((na, Tl), np.int8)
    last_in = np.full((na, K), -1, np.int64)
    final = np.zeros((na, K), bool)
    g2 = np.full((na, Tl, 2), -1, np.int64)
    # agents in buckets of similar lane counts: the [agents, steps, lanes] arrays stay small
    # (a column an agent does not have is never in its closest set: the results do not
    # depend on the buckets); most agents have one lane, a bucket of their own
    lo_k = 1
    for hi_k in (1, 2, 4, 8, 16, K):
        if hi_k < lo_k:
            continue
        sub = np.nonzero((cnt >= lo_k) & (cnt <= hi_k))[0]
        lo_k = hi_k + 1
        if len(sub) == 0:
            continue
        pick = np.isin(g_agent, sub)
        pos_in = np.searchsorted(sub, g_agent[pick])
        kk = min(hi_k, K)
        D3 = np.full((len(sub), kk, Tl), big, np.float32)
        D3[pos_in, col[pick]] = D[pick]
        S3 = None
        if not links.all():
            S3 = np.zeros((len(sub), kk, Tl), np.float32)
            S3[pos_in, col[pick]] = Sd[pick]
        r = _lane_block(ch, cfg, D3, S3, colg[sub, :kk], is_int, V[sub],
                        links[ch.scene_of[ag[sub]]], graph, w, t0 - lo)
        lab[sub], last_in[sub, :kk], final[sub, :kk], g2[sub] = r
    full = np.zeros((len(ch.scene_of), T - t0), np.int8)
    full[ag] = lab[:, t0 - lo:]
    # successors (depth <= 2) of the lanes of the agent's last valid step, padded [na, S]
    # (Follow asks only whether a lane is among them: the order in a row is immaterial)
    fa, fc = np.nonzero(final)
    fl = colg[fa, fc]
    ul, inv = np.unique(fl, return_inverse=True)
    so_i, so_l = _successors(graph, ul, cfg.follow_successor_depth)
    # per used lane its successors, then per (agent, final lane) pair
    order = np.argsort(so_i, kind="stable")
    so_i, so_l = so_i[order], so_l[order]
    ucnt = np.bincount(so_i, minlength=len(ul))
    ustart = np.cumsum(ucnt) - ucnt
    ns = ucnt[inv]
    ag_of = np.repeat(fa, ns)
    flat = so_l[np.repeat(ustart[inv], ns) + np.arange(int(ns.sum()))
                - np.repeat(np.cumsum(ns) - ns, ns)]
    cnt = np.bincount(ag_of, minlength=na)
    S = max(1, int(cnt.max()) if len(cnt) else 1)
    succ_pad = np.full((na, S), -1, np.int64)
    if len(flat):
        colp = np.arange(len(flat)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        succ_pad[ag_of, colp] = flat
    row = np.full(len(ch.scene_of), -1, np.int64)
    row[ag] = np.arange(na)
    return {"label": full, "row": row, "colg": colg, "last_in": last_in, "final": final,
            "near2": g2, "succ_pad": succ_pad, "n_lanes": len(lanes), "lanes": lanes,
            "lane_scene": lane_scene, "pts": pts, "pt_off": np.concatenate([[0], np.cumsum(npts)]),
            "is_int": is_int, "graph": graph, "lo": lo, "near_first": near_first,
            "seg_a": sa, "seg_b": sb, "seg_lane": seg_lane, "seg_scene": seg_scene,
            "pair_off": pair_off, "pair_seg": ri}


def _lane_block(ch, cfg, D3, S3, colg, is_int, V, has_links, graph: _LaneGraph, w: int,
                f0: int):
    """Lane labels of a block of agents. ``D3 [n, K, Tl]`` distances to the agents' lane
    columns ``colg [n, K]`` (lanes before steps: reductions over the few lanes then run
    along the contiguous steps); ``f0``: index of t = 0 in the steps. Returns (labels [n, Tl]
    before the skip fill-in is applied to, last_in [n, K], final [n, K], the two nearest lanes
    of the closest set [n, Tl, 2], -1 where it holds fewer)."""
    big = np.float32(1e9)
    n, K, Tl = D3.shape
    colint = np.where(colg >= 0, is_int[np.maximum(colg, 0)], False)
    dmin = D3.min(1)
    in_set = ((D3 < cfg.lane_tie) | (D3 <= dmin[:, None, :])) & V[:, None, :]
    skip_int = (in_set & colint[:, :, None]).any(1)
    cs = np.zeros((n, K, Tl + 1), np.int16)
    np.cumsum(in_set, axis=2, out=cs[:, :, 1:])
    tt = np.arange(Tl)
    before = (cs[:, :, :Tl] - cs[:, :, np.maximum(tt - w, 0)]) > 0
    after = (cs[:, :, np.minimum(tt + w, Tl)] - cs[:, :, :Tl]) > 0
    nb = before.sum(1)
    n_after = after.sum(1)
    skip = skip_int | (nb > cfg.lane_window_max_lanes) | (n_after > cfg.lane_window_max_lanes) \
        | (nb == 0) | (n_after == 0)
    # lane relations between the columns of each agent, looked up only where the before /
    # after sets share no lane (elsewhere the step is LaneKeep whatever the graph says)
    far = dmin > cfg.lane_max_dist
    shared = (before & after).any(1)
    need = ~shared & ~skip & ~far & V
    keep = shared.copy()
    chl = np.zeros((n, Tl), bool)
    chr_ = np.zeros((n, Tl), bool)
    if need.any():
        involved = ((before | after) & need[:, None, :]).any(2)  # [n, K]
        rel = _lane_relations(graph, _unique(colg[involved & (colg >= 0)]))
        big_l = np.int64(len(graph.lanes) + 1)
        valid_q = involved[:, :, None] & involved[:, None, :] & ~np.eye(K, dtype=bool)[None]
        qa, qk, qk2 = np.nonzero(valid_q)
        bits = np.zeros(len(qa), np.int8)
        if len(rel["keys"]) and len(qa):
            q = colg[qa, qk] * big_l + colg[qa, qk2]
            pos_ = np.minimum(np.searchsorted(rel["keys"], q), len(rel["keys"]) - 1)
            bits = np.where(rel["keys"][pos_] == q, rel["bits"][pos_], 0)
        rows = np.nonzero(need.any(1))[0]  # only agents with such steps
        sel = np.isin(qa, rows)
        qa, qk, qk2, bits = qa[sel], qk[sel], qk2[sel], bits[sel]
        ra = np.searchsorted(rows, qa)
        # relation matrices transposed ([row, to, from]) so that rel @ before is [row, to, t]
        cont = np.zeros((len(rows), K, K), np.float32)
        left = np.zeros((len(rows), K, K), np.float32)
        right = np.zeros((len(rows), K, K), np.float32)
        cont[ra, qk2, qk] = (bits & 1) > 0
        left[ra, qk2, qk] = (bits & 2) > 0
        right[ra, qk2, qk] = (bits & 4) > 0
        bf = before[rows].astype(np.float32)
        af = after[rows]
        nr = need[rows]
        keep[rows] |= (((cont @ bf) > 0) & af).any(1) & nr
        chl[rows] = (((left @ bf) > 0) & af).any(1) & nr
        chr_[rows] = (((right @ bf) > 0) & af).any(1) & nr
        # maps without neighbour links: the signed offsets decide (left positive)
        geo = ~has_links[rows]
        if geo.any() and S3 is not None:
            g_ = rows[geo]
            bo = before[g_] & ~after[g_]
            ao = after[g_] & ~before[g_]
            kb = np.where(bo, D3[g_], big).argmin(1)
            ka = np.where(ao, D3[g_], big).argmin(1)
            sb_ = np.take_along_axis(S3[g_], kb[:, None, :], 1)[:, 0]
            sa_ = np.take_along_axis(S3[g_], ka[:, None, :], 1)[:, 0]
            sep = np.abs(sb_ - sa_)
            possible = bo.any(1) & ao.any(1) & (sep >= 1.5) & (sep <= 6.0) & ~keep[g_] & need[g_]
            chl[g_] = possible & (sb_ > sa_)
            chr_[g_] = possible & (sb_ < sa_)
    lab = np.zeros((n, Tl), np.int8)
    lab[chr_] = TOK["LaneChangeRight"]
    lab[chl & ~chr_] = TOK["LaneChangeLeft"]
    lab[keep] = TOK["LaneKeep"]
    lab[far] = 0
    lab[skip & ~far] = -1
    lab[~V] = 0
    lab = _ffill_skips(lab)
    if cfg.lane_change_end_offset > 0 and K >= 2:
        _lane_change_at_end(cfg, lab, D3, colg, V, w, graph)
    # for Follow: the last future step each column is in the closest set, the lanes of the
    # agent's last valid step, and per step its two closest lanes
    fut = in_set[:, :, f0:] & ~far[:, None, f0:]
    tf = np.arange(Tl - f0)[None, None, :]
    last_in = np.where(fut, tf, -1).max(2)
    Vf = V[:, f0:]
    lastv = np.where(Vf.any(1), (Tl - f0 - 1) - np.argmax(Vf[:, ::-1], 1), 0)
    ar = np.arange(n)
    final = fut[ar, :, lastv]
    d2 = np.where(in_set & ~far[:, None, :], D3, big)
    # the nearest column per step and the next one (argmin over the columns, then again with
    # the first set to big), in passes over the few columns: strict < keeps argmin's choice,
    # the first of equal distances (an argmin over a middle axis copies the array first)
    k1 = np.zeros((n, Tl), np.int64)
    d1 = d2[:, 0].copy()
    for k in range(1, K):
        k1[d2[:, k] < d1] = k
        np.minimum(d1, d2[:, k], out=d1)
    g2 = np.full((n, Tl, 2), -1, np.int64)
    g2[..., 0] = np.where(d1 < big, np.take_along_axis(colg, k1, 1), -1)
    if K >= 2:
        k2 = np.zeros((n, Tl), np.int64)
        dk = np.where(k1 == 0, big, d2[:, 0])
        for k in range(1, K):
            v = np.where(k1 == k, big, d2[:, k])
            k2[v < dk] = k
            np.minimum(dk, v, out=dk)
        # none: every other column is big (argmin's column 0 may then be the first one)
        ok2 = (k2 != k1) & (dk < big)
        g2[..., 1] = np.where(ok2, np.take_along_axis(colg, k2, 1), -1)
    return lab, last_in, final, g2


def _lane_change_at_end(cfg, lab, D3, colg, V, w, graph: _LaneGraph):
    """A lane change under way where the trajectory ends: at the last valid step the agent is
    ``lane_change_end_offset`` or more off its nearest lane's centreline, has moved away from
    it and toward the second nearest over the last window, and that lane is the nearest's
    left / right neighbour (lane graph). Labels that last step (in place). ``D3 [n, K, Tl]``."""
    big = np.float32(1e9)
    n, _, Tl = D3.shape
    ar = np.arange(n)
    lv = np.where(V.any(1), Tl - 1 - np.argmax(V[:, ::-1], 1), 0)
    wv = np.maximum(lv - w, 0)
    dl = D3[ar, :, lv].copy()
    k1 = dl.argmin(1)
    d1 = dl[ar, k1]
    dl[ar, k1] = big
    k2 = dl.argmin(1)
    d2 = dl[ar, k2]
    moving = (D3[ar, k1, wv] < d1 - 0.05) & (D3[ar, k2, wv] > d2 + 0.05) & V[ar, wv]
    cand = (d1 >= cfg.lane_change_end_offset) & (d2 <= cfg.lane_max_dist) & moving \
        & (lab[ar, lv] == TOK["LaneKeep"]) & V[ar, lv]
    if not cand.any():
        return
    g1, g2 = colg[ar, k1], colg[ar, k2]
    cand &= (g1 >= 0) & (g2 >= 0)
    rel = _lane_relations(graph, _unique(g1[cand]))
    if not len(rel["keys"]):
        return
    q = g1 * np.int64(len(graph.lanes) + 1) + g2
    pos_ = np.minimum(np.searchsorted(rel["keys"], q), len(rel["keys"]) - 1)
    bits = np.where(cand & (rel["keys"][pos_] == q), rel["bits"][pos_], 0)
    left, right = (bits & 2) > 0, (bits & 4) > 0
    lab[ar[left & ~right], lv[left & ~right]] = TOK["LaneChangeLeft"]
    lab[ar[right & ~left], lv[right & ~left]] = TOK["LaneChangeRight"]


class _LaneGraph:
    """The chunk's lane graph, resolved on demand (only lanes the filters touch, a batch at a
    time): successors / predecessors as padded rows of chunk lane indices (in the lane's
    order, -1 after the last), left / right neighbours as chunk lane indices (-1: none),
    all through the lane's own scene (ids the scene does not hold are left out; a duplicated
    id resolves to the scene's last lane of that id)."""

    KINDS = ("successors", "predecessors")

    def __init__(self, scenes, lanes, lane_scene: np.ndarray, n_lanes: np.ndarray):
        self.scenes, self.lanes = scenes, lanes
        self.lane_scene = lane_scene
        self._code_of: dict[str, int] | None = None
        L = len(lanes)
        self._links = {k: np.full((L, 1), -1, np.int64) for k in self.KINDS}
        self._have = {k: np.zeros(L, bool) for k in self.KINDS + ("sides",)}
        self._sides = np.full((L, 2), -1, np.int64)

    def _resolve(self, owners: np.ndarray, ids: list) -> np.ndarray:
        """Chunk lane index of each id in its owner lane's scene (-1: not there / None).

        One dict codes every distinct id of the chunk (built on first use); a lane is then
        the key ``scene * (L + 1) + code``, searched in the sorted keys of the chunk's lanes
        (for an id repeated within a scene, the key holds the scene's last lane of it)."""
        n = len(ids)
        if self._code_of is None:
            L = len(self.lanes)
            code_of: dict[str, int] = {}
            code = np.fromiter(map(code_of.setdefault, map(operator.attrgetter("id"), self.lanes),
                                   itertools.count()), np.int64, L)
            key = self.lane_scene * np.int64(L + 1) + code
            ukey, first = np.unique(key[::-1], return_index=True)  # first of reversed: last
            self._code_of, self._keys, self._key_lane = code_of, ukey, (L - 1) - first
        if n == 0 or not len(self._keys):
            return np.full(n, -1, np.int64)
        # ids are str (Lane makes them so): None is never a key and resolves to -1
        c = np.fromiter(map(self._code_of.get, ids, itertools.repeat(-1)), np.int64, n)
        q = self.lane_scene[owners] * np.int64(len(self.lanes) + 1) + c
        pos = np.minimum(np.searchsorted(self._keys, q), len(self._keys) - 1)
        return np.where((c >= 0) & (self._keys[pos] == q), self._key_lane[pos], -1)

    def links(self, kind: str, gs: np.ndarray) -> np.ndarray:
        """``[len(gs), D]`` successors / predecessors of lanes ``gs`` (padded with -1)."""
        gs = np.asarray(gs, np.int64)
        have = self._have[kind]
        miss = _unique(gs[~have[gs]])
        if len(miss):
            # attribute reads and flattening in C (map / chain), not per lane in Python
            tup = list(map(operator.attrgetter(kind), map(self.lanes.__getitem__, miss.tolist())))
            cnt = np.fromiter(map(len, tup), np.int64, len(tup))
            owners = np.repeat(miss, cnt)
            tgt = self._resolve(owners, list(itertools.chain.from_iterable(tup)))
            found = tgt >= 0
            fo = owners[found]
            rank = np.arange(len(fo)) - np.searchsorted(fo, fo)  # order within the lane
            mat = self._links[kind]
            need = int(rank.max()) + 1 if len(rank) else 1
            if need > mat.shape[1]:
                mat = np.concatenate([mat, np.full((len(mat), need - mat.shape[1]), -1,
                                                   np.int64)], 1)
                self._links[kind] = mat
            mat[fo, rank] = tgt[found]
            have[miss] = True
        return self._links[kind][gs]

    def sides(self, gs: np.ndarray) -> np.ndarray:
        """``[len(gs), 2]`` (left, right) neighbours of lanes ``gs``, -1 for none."""
        gs = np.asarray(gs, np.int64)
        have = self._have["sides"]
        miss = _unique(gs[~have[gs]])
        if len(miss):
            got = list(map(self.lanes.__getitem__, miss.tolist()))
            ids = list(map(operator.attrgetter("left_neighbor"), got))
            ids += map(operator.attrgetter("right_neighbor"), got)
            r = self._resolve(np.concatenate([miss, miss]), ids)
            self._sides[miss, 0], self._sides[miss, 1] = r[: len(got)], r[len(got):]
            have[miss] = True
        return self._sides[gs]


def _expand(graph: _LaneGraph, kind: str, owner: np.ndarray, gs: np.ndarray):
    """The links of lanes ``gs`` flattened in order: (owner of each, lane)."""
    if not len(gs):
        return owner[:0], gs[:0]
    m = graph.links(kind, gs)
    r, c = np.nonzero(m >= 0)
    return owner[r], m[r, c]


def _successors(graph: _LaneGraph, used: np.ndarray, depth: int = 2):
    """The successors of depth <= ``depth`` of the lanes ``used``: (index into ``used``,
    chunk lane index) pairs (any order; a lane may repeat)."""
    used = np.asarray(used, np.int64)
    own, front = np.arange(len(used)), used
    outs_o, outs_l = [], []
    for _ in range(depth):
        own, front = _expand(graph, "successors", own, front)
        outs_o.append(own)
        outs_l.append(front)
    return np.concatenate(outs_o), np.concatenate(outs_l)


def _lane_relations(graph: _LaneGraph, used: np.ndarray) -> dict[str, Any]:
    """Relations among the ``used`` lanes, as sorted keys ``g * (L + 1) + h``: continuation
    (successor / predecessor chains of depth <= 2, symmetric), left / right neighbour (of a
    lane or of its direct continuation)."""
    used = np.asarray(used, np.int64)
    bigl = np.int64(len(graph.lanes) + 1)
    s1o, s1 = _expand(graph, "successors", used, used)
    s2o, s2 = _expand(graph, "successors", s1o, s1)
    p1o, p1 = _expand(graph, "predecessors", used, used)
    p2o, p2 = _expand(graph, "predecessors", p1o, p1)
    go = np.concatenate([s1o, s2o, p1o, p2o])
    h = np.concatenate([s1, s2, p1, p2])
    bo = np.concatenate([used, s1o, p1o])  # the lane, its direct successors, predecessors
    b = np.concatenate([used, s1, p1])
    sd = graph.sides(b) if len(b) else np.zeros((0, 2), np.int64)
    lm, rm = sd[:, 0] >= 0, sd[:, 1] >= 0
    allk = np.concatenate([go * bigl + h, h * bigl + go, bo[lm] * bigl + sd[lm, 0],
                           bo[rm] * bigl + sd[rm, 1]])
    allb = np.concatenate([np.full(2 * len(h), 1, np.int8), np.full(int(lm.sum()), 2, np.int8),
                           np.full(int(rm.sum()), 4, np.int8)])
    keys, inv = np.unique(allk, return_inverse=True)
    bits = np.zeros(len(keys), np.int8)
    np.bitwise_or.at(bits, inv, allb)
    return {"keys": keys, "bits": bits}


# ============================================================================ pairs
def _pairs(ch: _Chunk, cfg: SyntheticConfig, elig: np.ndarray):
    """(target, other) flat agent pairs: eligible targets x selected others of the scene."""
    tg = np.nonzero(elig)[0]
    ot = np.nonzero(ch.slot >= 0)[0]  # sorted by flat index, hence by scene
    if len(tg) == 0 or len(ot) == 0:
        return None
    li, ri = _cross_groups(ch.scene_of[tg], ch.scene_of[ot], len(ch.scenes))
    i, j = tg[li], ot[ri]
    keep = i != j
    if not keep.any():
        return None
    return i[keep], j[keep]


def _follow(ch: _Chunk, cfg: SyntheticConfig, pairs, heading: np.ndarray, lane):
    """Follow segments: per step the nearest other agent ahead on the target's path."""
    i, j = pairs
    T, t0, dt = ch.T, ch.t0, ch.dt
    sl = slice(t0, T)
    pi, pj = ch.pos[i, sl], ch.pos[j, sl]
    vi, vj = ch.valid[i, sl], ch.valid[j, sl]
    hrad = np.radians(heading[:, sl])  # per agent once, gathered per pair
    cos_a, sin_a = np.cos(hrad), np.sin(hrad)
    dx = pj[..., 0] - pi[..., 0]
    dy = pj[..., 1] - pi[..., 1]
    c, s = cos_a[i], sin_a[i]
    x = dx * c + dy * s
    y = -dx * s + dy * c
    dist = np.sqrt(dx * dx + dy * dy)
    ahead = vi & vj & (x > 0) & (dist <= cfg.follow_max_gap) & (dist >= cfg.follow_min_gap)
    # without a map: within the corridor along the target's heading and clearly ahead
    # (not side by side, as pedestrians walking together are); the heading difference is
    # needed only where the first two hold
    ay = np.abs(y)
    corridor = (ay <= cfg.follow_lateral) & (x > 2 * ay)
    cr, ct = np.nonzero(corridor)
    hdiff = np.abs(_wrap_deg(np.degrees(hrad[j[cr], ct] - hrad[i[cr], ct])))
    corridor[cr, ct] = hdiff <= cfg.follow_max_heading_diff
    # where ``ahead`` is false nothing below matters (f = ahead & onpath), so the on-path
    # tests are evaluated only at (pair, step)s that are ahead
    onpath = corridor.copy()
    if lane is not None and lane.get("row") is not None:
        row = lane["row"]
        ri_, rj_ = row[i], row[j]
        both = (ri_ >= 0) & (rj_ >= 0)
        if both.any():
            ri_c, rj_c = np.maximum(ri_, 0), np.maximum(rj_, 0)
            f0 = t0 - lane["lo"]
            near2 = lane["near2"]
            mapped = ahead & both[:, None] & (near2[ri_c, f0:, 0] >= 0) \
                & (near2[rj_c, f0:, 0] >= 0)
            pp, ts = np.nonzero(mapped)
            ra = ri_c[pp]
            gj = near2[rj_c[pp], f0 + ts]  # [Q, 2] the other's closest lanes there
            big_l = np.int64(lane["n_lanes"] + 1)
            # the target's lanes (row, lane) -> last future step (0-based from t0) in its set
            colg = lane["colg"]
            cr, cc = np.nonzero(colg >= 0)
            tkey = cr * big_l + colg[cr, cc]
            order = np.argsort(tkey)
            tkey, tlast = tkey[order], lane["last_in"][cr, cc][order]
            # successors of the target's last lanes
            sp = lane["succ_pad"]
            sr, sc_ = np.nonzero(sp >= 0)
            skey = _unique(sr * big_l + sp[sr, sc_])
            hit = np.zeros(len(pp), bool)
            for c2 in (0, 1):
                g = gj[:, c2]
                q = ra * big_l + g
                ok = g >= 0
                if len(tkey):
                    k = np.minimum(np.searchsorted(tkey, q), len(tkey) - 1)
                    hit |= ok & (tkey[k] == q) & (tlast[k] >= ts)  # on its lane, now or later
                if len(skey):
                    k = np.minimum(np.searchsorted(skey, q), len(skey) - 1)
                    hit |= ok & (skey[k] == q)  # on a successor of its last lane
            onpath[pp, ts] = hit
    # the paper's path notion as well: the other agent is where the target's own trajectory
    # goes later (within follow_lateral of it), e.g. ahead inside a junction
    cand = ahead & ~onpath
    rows = np.nonzero(cand.any(1))[0]
    if len(rows):
        onpath[rows] |= _near_path(pj[rows], cand[rows], _seg_blocks(pi[rows], vi[rows]),
                                   cfg.follow_lateral, later=True)
    f = ahead & onpath
    # only the nearest such agent is followed (the immediate leader)
    dm = np.where(f, dist, np.inf)
    gstart = np.nonzero(np.concatenate([[True], i[1:] != i[:-1]]))[0]
    gmin = np.minimum.reduceat(dm, gstart, axis=0)
    gmin = np.repeat(gmin, np.diff(np.append(gstart, len(i))), axis=0)
    f &= dm <= gmin
    r, st, en, _ = _runs(f.astype(np.int8))
    long_ = (en - st + 1) >= window_steps(cfg.follow_min_duration, dt)
    r, st, en = r[long_], st[long_], en[long_]
    return (i[r], st + t0, en + t0, np.full(len(r), TOK["Follow"], np.int16),
            ch.local[j[r]])


def _resample(poly: np.ndarray, spacing: float, max_len: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing`` metres along ``poly`` (from its first point, excluded) up to
    ``max_len``; returns (points [n, 2], arc length of each)."""
    seg = np.sqrt(((poly[1:] - poly[:-1]) ** 2).sum(-1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = min(float(cum[-1]), max_len)
    if total <= 1e-6:
        return np.zeros((0, 2)), np.zeros(0)
    q = np.arange(spacing, total + 1e-9, spacing)
    if len(q) == 0 or q[-1] < total - 1e-6:
        q = np.append(q, total)
    return np.stack([np.interp(q, cum, poly[:, 0]), np.interp(q, cum, poly[:, 1])], -1), q


def _start_lanes(ch: _Chunk, cfg: SyntheticConfig, lane, agents: np.ndarray,
                 steps: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The lane an extension starts on, per agent: the nearest lane (within
    ``lane_max_dist`` of the agent's point at ``steps``) running within
    ``yield_lane_heading`` of the agent's heading there; among lanes within ``lane_tie`` of
    that distance, the best aligned. Inside a junction, lanes of other connections (crossing,
    opposite, or sharing the first metres of a turn) pass as near as the agent's own, so the
    nearest lane alone often leads the path the wrong way. Returns chunk lane indices, -1
    for none."""
    out = np.full(len(agents), -1, np.int64)
    sa, sb, seg_lane, seg_scene = lane["seg_a"], lane["seg_b"], lane["seg_lane"], lane["seg_scene"]
    if len(agents) == 0 or len(sa) == 0:
        return out
    p = ch.pos[agents, steps].astype(np.float64)
    r = lane["row"][agents] if lane.get("row") is not None else None
    if r is not None and "pair_seg" in lane and (r >= 0).all():
        # the agents' candidates from _lanes (boxes of all their points grown by more than
        # lane_max_dist): the same pairs, in the same order, survive the test below
        off = lane["pair_off"]
        cnt = off[r + 1] - off[r]
        li = np.repeat(np.arange(len(agents)), cnt)
        ri = lane["pair_seg"][np.repeat(off[r], cnt) + np.arange(int(cnt.sum()))
                              - np.repeat(np.cumsum(cnt) - cnt, cnt)]
    else:
        li, ri = _cross_groups(ch.scene_of[agents], seg_scene, len(ch.scenes))
    m = cfg.lane_max_dist
    ok = ((np.minimum(sa[ri, 0], sb[ri, 0]) <= p[li, 0] + m)
          & (np.maximum(sa[ri, 0], sb[ri, 0]) >= p[li, 0] - m)
          & (np.minimum(sa[ri, 1], sb[ri, 1]) <= p[li, 1] + m)
          & (np.maximum(sa[ri, 1], sb[ri, 1]) >= p[li, 1] - m))
    li, ri = li[ok], ri[ok]
    a, b = sa[ri].astype(np.float64), sb[ri].astype(np.float64)
    d, _ = _point_seg(p[li, 0], p[li, 1], a[:, 0], a[:, 1], b[:, 0], b[:, 1], False)
    e = b - a
    h = np.radians(heading[agents, steps].astype(np.float64))[li]
    cos = (e[:, 0] * np.cos(h) + e[:, 1] * np.sin(h)) / np.maximum(np.hypot(e[:, 0], e[:, 1]),
                                                                     1e-9)
    ok = (d <= m) & (cos >= math.cos(math.radians(cfg.yield_lane_heading)))
    li, d, cos, gl = li[ok], d[ok], cos[ok], seg_lane[ri[ok]]
    if len(li) == 0:
        return out
    dmin = np.full(len(agents), np.inf)
    np.minimum.at(dmin, li, d)
    near = d <= dmin[li] + cfg.lane_tie
    li, cos, gl = li[near], cos[near], gl[near]
    order = np.lexsort((-cos, li))  # per agent, best aligned first
    first = np.concatenate([[True], li[order][1:] != li[order][:-1]])
    out[li[order][first]] = gl[order][first]
    return out


def _chain_polys(lane, starts: np.ndarray, forward: bool, fan: bool = False
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per start lane: the polyline of the lane and the lanes that continue it (forward:
    successors, else predecessors; depth 2, only a unique touching one; with ``fan``, every
    touching one, a chain per way), walked from the start lane's side (backward: reversed),
    padded to one length by repeating its last point. Only chains that hold a junction lane
    count (with ``fan``: every chain of a start one of whose chains does). Returns (the rows
    of ``starts`` that have such a chain, once per chain and in order, their polylines
    [m, L, 2] float64)."""
    pts, off, is_int, graph = lane["pts"], lane["pt_off"], lane["is_int"], lane["graph"]
    if "ends" not in lane:  # first and last point of every lane (both directions use them)
        lane["ends"] = (pts[off[:-1]], pts[off[1:] - 1])
    first_pt, last_pt = lane["ends"]
    uniq, inv = np.unique(starts, return_inverse=True)
    nu = len(uniq)
    chain = np.full((nu, 3), -1, np.int64)  # walk order from the start lane
    chain[:, 0] = uniq
    cu = np.arange(nu)  # the unique start of each chain
    kind = "successors" if forward else "predecessors"
    active = np.arange(nu)
    for level in (1, 2):
        if not len(active):
            break
        cur = chain[active, level - 1]
        owner, h = _expand(graph, kind, np.arange(len(cur)), cur)
        # the lanes that continue this one (touching it); none: the chain stops; a fork:
        # the chain stops, or (fan) branches into one chain per way on
        if forward:
            touch = np.abs(first_pt[h] - last_pt[cur[owner]]).sum(-1) < 1.0
        else:
            touch = np.abs(last_pt[h] - first_pt[cur[owner]]).sum(-1) < 1.0
        o, hh = owner[touch], h[touch]
        if fan and len(o):
            # _expand lists each lane's links in order: the first of each owner extends the
            # chain in place, every further one copies it into a new chain
            first = np.concatenate([[True], o[1:] != o[:-1]])
            chain[active[o[first]], level] = hh[first]
            new = chain[active[o[~first]]]
            new[:, level] = hh[~first]
            base = len(chain)
            chain = np.concatenate([chain, new])
            cu = np.concatenate([cu, cu[active[o[~first]]]])
            active = np.concatenate([active[o[first]], base + np.arange(len(new))])
            continue
        nt = np.bincount(o, minlength=len(cur))
        one = nt == 1
        nxt = np.full(len(cur), -1, np.int64)
        nxt[o[one[o]]] = hh[one[o]]
        chain[active[one], level] = nxt[one]
        active = active[one]
    has_int = (np.where(chain >= 0, is_int[np.maximum(chain, 0)], False)).any(1)
    if len(chain) == nu:  # one chain per unique start
        rows = np.nonzero(has_int[inv])[0]
        ch_r = chain[inv[rows]]  # [m, 3]
    else:  # the chains of each start row, in chain order: all its ways on, where one of
        # them holds a junction lane (a way on without one is a way on all the same)
        keep = np.nonzero((np.bincount(cu[has_int], minlength=nu) > 0)[cu])[0]
        keep = keep[np.argsort(cu[keep], kind="stable")]
        n_u = np.bincount(cu[keep], minlength=nu)
        off_u = np.concatenate([[0], np.cumsum(n_u)])
        c_s = n_u[inv]
        rows = np.repeat(np.arange(len(starts)), c_s)
        k_in = np.arange(int(c_s.sum())) - np.repeat(np.cumsum(c_s) - c_s, c_s)
        ch_r = chain[keep[off_u[inv[rows]] + k_in]]
    m = len(rows)
    if m == 0:
        return rows, np.zeros((0, 1, 2))
    ln_ = np.maximum(ch_r, 0)
    cnt = np.where(ch_r >= 0, off[ln_ + 1] - off[ln_], 0)  # points per chain lane
    n_r = cnt.sum(1)
    L = int(n_r.max())
    # forward: each lane's points in order; backward: the chain was [n2, n1, start]
    # concatenated and reversed, i.e. each lane's points reversed, start lane first
    if forward:
        st, step = off[ln_], 1
    else:
        st, step = off[ln_ + 1] - 1, -1
    c = cnt.ravel()
    flat = np.repeat(st.ravel(), c) + step * (np.arange(int(c.sum()))
                                              - np.repeat(np.cumsum(c) - c, c))
    row_of = np.repeat(np.arange(m), n_r)
    col = np.arange(len(flat)) - np.repeat(np.cumsum(n_r) - n_r, n_r)
    idx = np.empty((m, L), np.int64)
    idx[:] = flat[np.cumsum(n_r) - 1][:, None]  # pad: the last point
    idx[row_of, col] = flat
    return rows, pts[idx].astype(np.float64)


def _extensions(ch: _Chunk, cfg: SyntheticConfig, lane, agents: np.ndarray, forward: bool,
                speed: np.ndarray, heading: np.ndarray, fan: bool = False):
    """Paths beyond the window along the lane graph, for Yield.

    forward: from the agent's last valid point along its lane there (:func:`_start_lanes`:
    near and running the agent's way) and the unique successors of it (depth 2); backward:
    from its first valid point back along its lane and unique predecessors. Only when an
    intersection lane is involved (a junction, including one the agent is about to enter),
    at most ``yield_extend`` metres. Returns (points [n, E, 2], times [n, E] in window steps,
    ok [n, E]); E = 0 without a map. A path's first point (forward; last, backward) is the
    agent's own valid point it starts from. With ``fan`` (forward only) the chains branch at forks
    (:func:`_chain_polys`): the rows are paths, at least one per agent (empty where it has
    none), ordered by agent, and a fourth array gives each path's agent (row of ``agents``).
    """
    n = len(agents)
    empty = (np.zeros((n, 0, 2), np.float32), np.zeros((n, 0)), np.zeros((n, 0), bool))
    if fan:
        empty = empty + (np.arange(n),)
    if lane is None or lane.get("row") is None or n == 0:
        return empty
    T, dt = ch.T, ch.dt
    V = ch.valid[agents]
    anyv = V.any(1)
    step = np.where(anyv, (T - 1 - np.argmax(V[:, ::-1], 1)) if forward else np.argmax(V, 1), 0)
    g = _start_lanes(ch, cfg, lane, agents, step, heading)
    g[~anyv] = -1
    cand = np.nonzero(g >= 0)[0]
    sub, poly = _chain_polys(lane, g[cand], forward, fan)
    if not len(sub):
        return empty
    rows_a = cand[sub]
    own = None
    if fan:  # one row per chain, plus an empty one for each agent without a chain, by agent
        bare = np.ones(n, bool)
        bare[rows_a] = False
        bare = np.flatnonzero(bare)  # agents without a chain
        own_all = np.concatenate([rows_a, bare])
        order = np.argsort(own_all, kind="stable")
        own = own_all[order]
        pos = np.empty(len(own_all), np.int64)
        pos[order] = np.arange(len(own_all))
    L = poly.shape[1]
    a = agents[rows_a]
    st = step[rows_a]
    p = ch.pos[a, st].astype(np.float64)
    s0, e = poly[:, :-1], poly[:, 1:] - poly[:, :-1]
    den = (e * e).sum(-1)
    u = np.clip(((p[:, None] - s0) * e).sum(-1) / np.maximum(den, 1e-12), 0, 1)
    q = s0 + u[..., None] * e
    d2 = np.where(den > 0, ((q - p[:, None]) ** 2).sum(-1), np.inf)
    d2[:, 0] = np.minimum(d2[:, 0], ((q[:, 0] - p) ** 2).sum(-1))  # all zero-length: seg 0
    kk = np.argmin(d2, 1)
    ar = np.arange(len(rows_a))
    # arc length along the chain from the agent's projection
    seg = np.sqrt(den)
    cum = np.concatenate([np.zeros((len(ar), 1)), np.cumsum(seg, 1)], 1)  # at vertices
    s_p = cum[ar, kk] + u[ar, kk] * seg[ar, kk]
    arc_v = cum - s_p[:, None]  # vertices' arc from the projection (negative: behind)
    total = np.minimum(arc_v[:, -1], cfg.yield_extend)
    spacing = cfg.yield_extend_spacing
    R = int(np.ceil(cfg.yield_extend / spacing)) + 1
    qa = spacing * np.arange(1, R + 1)[None, :].repeat(len(ar), 0)
    # the points every spacing metres up to total, then total itself (as _resample)
    inside = qa <= total[:, None] + 1e-9
    nq = inside.sum(1)
    last = np.where(nq > 0, qa[ar, np.maximum(nq - 1, 0)], -np.inf)
    add_end = last < total - 1e-6
    qa = np.where(inside, qa, np.inf)
    qa[ar[add_end], nq[add_end]] = total[add_end]
    okq = np.isfinite(qa) & (total[:, None] > 1e-6)
    qa_c = np.where(okq, qa, 0.0)
    # interpolate on the vertices at or after the projection
    arc_f = np.where(np.arange(L)[None, :] > kk[:, None], arc_v, -np.inf)
    arc_f[ar, kk] = 0.0
    base = np.where(np.arange(L)[None, :] >= kk[:, None], arc_f, -np.inf)
    j = np.clip((base[:, None, :] <= qa_c[:, :, None]).sum(-1) - 1, 0, L - 2)  # [m, R]
    j = np.maximum(j, kk[:, None])
    x0 = np.where((j == kk[:, None])[..., None], q[ar, kk][:, None, :],
                  poly[ar[:, None], j])
    a_lo = np.where(j == kk[:, None], 0.0, arc_v[ar[:, None], j])
    x1 = poly[ar[:, None], j + 1]
    a_hi = arc_v[ar[:, None], j + 1]
    w = np.clip((qa_c - a_lo) / np.maximum(a_hi - a_lo, 1e-12), 0, 1)[..., None]
    ext = x0 + w * (x1 - x0)
    v = np.maximum(speed[a, st].astype(np.float64), cfg.yield_extend_speed)
    tt = st[:, None] + (qa_c / v[:, None] / dt if forward else -qa_c / v[:, None] / dt)
    # each path starts at the agent's own point (the anchor, at its step): a track that
    # ends (or starts) inside the window joins its extension there, not across the
    # window's columns after (before) it, which are not valid
    E = int(okq.sum(1).max()) + 1
    nr = n if own is None else len(own)
    P = np.zeros((nr, E, 2), np.float32)
    Tt = np.zeros((nr, E))
    ok = np.zeros((nr, E), bool)
    # okq is a prefix of each row: forward rows start at column 0 (the anchor) and run
    # out; backward ones run far to near, right-aligned (column E - 1 is the anchor)
    ra = rows_a if own is None else pos[ar]
    anchor = 0 if forward else E - 1
    P[ra, anchor] = ch.pos[a, st]
    Tt[ra, anchor] = st
    ok[ra, anchor] = True
    rr, cc = np.nonzero(okq)
    dest = rows_a[rr] if own is None else pos[rr]
    dc = cc + 1 if forward else E - 2 - cc
    P[dest, dc] = ext[rr, cc]
    Tt[dest, dc] = tt[rr, cc]
    ok[dest, dc] = True
    return (P, Tt, ok) if own is None else (P, Tt, ok, own)


_BLOCK = 8  # segments per block in the culled path tests
_CULL_MARGIN = 0.05  # m added to box tests (far above float32 rounding at these scales)


def _seg_blocks(p: np.ndarray, v: np.ndarray, blk: int = _BLOCK):
    """Segments of paths ``p [Q, n, 2]`` (valid where both ends are) padded to whole blocks,
    with each block's bounding box. Returns (a [Q, nb*blk, 2], b, ok [Q, nb*blk],
    box [Q, nb, 4] as x0, x1, y0, y1; +-inf for a block without a valid segment, and
    packed [Q, nb, blk, 5]: ax, ay, bx, by, ok (1 / 0) of each block, for one gather)."""
    Q, n = p.shape[:2]
    ns = max(n - 1, 0)
    nb = max(1, -(-ns // blk))
    pad = nb * blk - ns
    a = np.concatenate([p[:, :-1], np.zeros((Q, pad, 2), p.dtype)], 1)
    b = np.concatenate([p[:, 1:], np.zeros((Q, pad, 2), p.dtype)], 1)
    ok = np.concatenate([v[:, 1:] & v[:, :-1], np.zeros((Q, pad), bool)], 1)
    box = np.empty((Q, nb, 4), p.dtype)
    for c in (0, 1):
        lo = np.where(ok, np.minimum(a[..., c], b[..., c]), np.inf).reshape(Q, nb, blk)
        hi = np.where(ok, np.maximum(a[..., c], b[..., c]), -np.inf).reshape(Q, nb, blk)
        x0, x1 = lo[..., 0].copy(), hi[..., 0].copy()
        for k in range(1, blk):  # min / max over the block, slice by slice (short axis)
            np.minimum(x0, lo[..., k], out=x0)
            np.maximum(x1, hi[..., k], out=x1)
        box[..., 2 * c], box[..., 2 * c + 1] = x0, x1
    packed = np.concatenate([a, b, ok[..., None].astype(p.dtype)], -1).reshape(Q, nb, blk, 5)
    return a, b, ok, box, packed


def _near_path(pa: np.ndarray, va: np.ndarray, blocks_b, r: float,
               later: bool = False) -> np.ndarray:
    """``[Q, na]``: the valid point of path a lies within ``r`` (:func:`_point_seg`) of a
    valid segment of path b (``later``: of one whose index is at least the point's;
    ``blocks_b``: :func:`_seg_blocks` of path b).
    Distances are computed only for blocks of b's segments whose box, grown by ``r``, holds
    the point (the test's outcome is the same as for all)."""
    Q, na = pa.shape[:2]
    out = np.zeros((Q, na), bool)
    sa, _, _, box, packed = blocks_b
    if Q == 0 or sa.shape[1] == 0:
        return out
    g = r + _CULL_MARGIN
    x, y = pa[..., 0][..., None], pa[..., 1][..., None]
    near = ((x >= box[:, None, :, 0] - g) & (x <= box[:, None, :, 1] + g)
            & (y >= box[:, None, :, 2] - g) & (y <= box[:, None, :, 3] + g)
            & va[..., None])
    if later:
        near &= (np.arange(near.shape[2]) * _BLOCK + _BLOCK - 1)[None, None, :] \
            >= np.arange(na)[None, :, None]
    q, k, blk = np.nonzero(near)
    if not len(q):
        return out
    S = packed[q, blk]  # [M, blk, 5]
    pt = pa[q, k]
    d, _ = _point_seg(pt[:, None, 0], pt[:, None, 1], S[..., 0], S[..., 1], S[..., 2],
                      S[..., 3], False)
    use = S[..., 4] > 0
    if later:
        use &= (blk[:, None] * _BLOCK + np.arange(_BLOCK)[None, :]) >= k[:, None]
    hit = (np.where(use, d, np.inf) <= r).any(1)
    out[q[hit], k[hit]] = True
    return out


def _crossings(blocks_a, blocks_b, na: int, nb: int):
    """Proper crossings of the valid segments of paths a and b (strict orientation test):
    per segment of a ``[Q, na-1]`` and of b ``[Q, nb-1]``, whether it crosses one of the
    other's (``na, nb``: points per path; blocks from :func:`_seg_blocks`). Only pairs of
    segment blocks whose boxes overlap are tested."""
    a0, _, _, boxa, pka = blocks_a
    _, _, _, boxb, pkb = blocks_b
    Q = len(a0)
    ca = np.zeros((Q, max(na - 1, 0)), bool)
    cb = np.zeros((Q, max(nb - 1, 0)), bool)
    if Q == 0 or na < 2 or nb < 2:
        return ca, cb
    g = _CULL_MARGIN
    over = ((boxa[:, :, None, 0] <= boxb[:, None, :, 1] + g)
            & (boxb[:, None, :, 0] <= boxa[:, :, None, 1] + g)
            & (boxa[:, :, None, 2] <= boxb[:, None, :, 3] + g)
            & (boxb[:, None, :, 2] <= boxa[:, :, None, 3] + g))
    q, ba, bb = np.nonzero(over)
    if not len(q):
        return ca, cb
    SA, SB = pka[q, ba], pkb[q, bb]  # [M, blk, 5]
    A0, A1 = SA[:, :, None, 0:2], SA[:, :, None, 2:4]
    C0, C1 = SB[:, None, :, 0:2], SB[:, None, :, 2:4]

    def orient(ax, ay, bx, by, cx, cy):
        return (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)

    # b's ends on either side of segment a, for every segment pair of the blocks; a's ends
    # on either side of b only where that holds (the same values, on the few such pairs)
    o1 = orient(A0[..., 0], A0[..., 1], A1[..., 0], A1[..., 1], C0[..., 0], C0[..., 1])
    o2 = orient(A0[..., 0], A0[..., 1], A1[..., 0], A1[..., 1], C1[..., 0], C1[..., 1])
    m, ka, kb = np.nonzero((o1 * o2 < 0) & (SA[:, :, None, 4] > 0) & (SB[:, None, :, 4] > 0))
    a0, a1 = SA[m, ka, 0:2], SA[m, ka, 2:4]
    c0, c1 = SB[m, kb, 0:2], SB[m, kb, 2:4]
    o3 = orient(c0[:, 0], c0[:, 1], c1[:, 0], c1[:, 1], a0[:, 0], a0[:, 1])
    o4 = orient(c0[:, 0], c0[:, 1], c1[:, 0], c1[:, 1], a1[:, 0], a1[:, 1])
    x = o3 * o4 < 0
    m, ka, kb = m[x], ka[x], kb[x]
    sa_ = ba[m] * _BLOCK + ka  # the crossing segments' indices (padding: beyond the last)
    ok = sa_ < ca.shape[1]
    ca[q[m][ok], sa_[ok]] = True
    sb_ = bb[m] * _BLOCK + kb
    ok = sb_ < cb.shape[1]
    cb[q[m][ok], sb_[ok]] = True
    return ca, cb
    return ca, cb


#: False: ``yield_fork="every"`` tests every path of every pair in one pass (the plain
#: computation, for tests); True: the first path of each pair, then the others of the pairs
#: that yield on it (the same result)
_YIELD_TWO_PASS = True


def _end_speed(ch: _Chunk, agents: np.ndarray, seconds: float) -> np.ndarray:
    """Mean speed (m/s) of ``agents`` over their last ``seconds`` observed: the distance
    from their first valid point in that span to their last valid one, over the time
    between them (0 where the span holds one valid point)."""
    v = ch.valid[agents]
    T = v.shape[1]
    last = T - 1 - np.argmax(v[:, ::-1], 1)
    w = max(1, int(round(seconds / ch.dt)))
    tt = np.arange(T)[None, :]
    first = np.argmax(v & (tt >= (last - w)[:, None]), 1)
    d = ch.pos[agents, last] - ch.pos[agents, first]
    span = (last - first) * ch.dt
    dist = np.sqrt((d.astype(np.float64) ** 2).sum(-1))
    return np.where(span > 0, dist / np.maximum(span, 1e-12), 0.0)


def _window_samples(ch: _Chunk, idx: np.ndarray):
    """Yield's window paths: every agent's points at the sampled steps ``idx`` (which hold
    the window's first and last steps), as ``[N, n, 2]`` points, validity and times in
    window steps.

    A track that starts or ends inside the window keeps its own first and last observed
    points: where such a step is not a sampled one, it takes the place of the (invalid)
    sampled column just before its first step and just after its last. The path then runs
    on to the point where its lane extension is anchored (:func:`_extensions`) instead of
    stopping up to ``yield_time_step`` short of it. Valid sampled points are never
    replaced."""
    P = ch.pos[:, idx]
    V = ch.valid[:, idx]
    Tm = np.broadcast_to(idx.astype(float), V.shape).copy()
    T = ch.valid.shape[1]
    a = np.flatnonzero(ch.valid.any(1))
    va = ch.valid[a]
    last = T - 1 - np.argmax(va[:, ::-1], 1)
    first = np.argmax(va, 1)
    for st, c in ((last, np.searchsorted(idx, last, side="left")),  # the column at or after
                  (first, np.searchsorted(idx, first, side="right") - 1)):  # at or before
        fix = idx[c] != st
        r, cc, s_ = a[fix], c[fix], st[fix]
        P[r, cc] = ch.pos[r, s_]
        V[r, cc] = True
        Tm[r, cc] = s_
    return P, V, Tm


def _yield(ch: _Chunk, cfg: SyntheticConfig, pairs, speed: np.ndarray, lane=None,
           debug: dict | None = None, heading: np.ndarray | None = None):
    """Yield segments: the target reaches the area where its path meets the other's more
    than ``yield_time_gap`` after the other, slowing on its approach. Paths are the window
    trajectories at ``yield_time_step``, extended along the lane graph in junctions; where
    the target's lane forks ahead, per ``yield_fork`` (one path per way on: a pair is
    tested once per path of its target and yields on every one, or on any one)."""
    i, j = pairs
    T, t0, dt = ch.T, ch.t0, ch.dt
    if heading is None:
        heading = np.degrees(ch.scene_heading)
    k = max(1, int(round(cfg.yield_time_step / dt)))
    idx = np.arange(0, T, k)
    if idx[-1] != T - 1:
        idx = np.append(idx, T - 1)
    big = 1e9
    empty = (np.zeros(0, np.int64),) * 3 + (np.zeros(0, np.int16), np.zeros(0, np.int64))
    # necessary over the whole window: the target slows (or nearly stops) somewhere
    run = np.maximum.accumulate(np.where(ch.valid, speed, -np.inf), axis=1)
    slows = (np.where(ch.valid, run - speed, -np.inf).max(1) >= cfg.yield_min_slowdown) \
        | (np.where(ch.valid, speed, np.inf).min(1) < cfg.yield_stop_speed)
    ok = (ch.valid[j].sum(1) >= 2) & slows[i]
    if not ok.any():
        return empty
    i, j = i[ok], j[ok]
    # per agent extensions (computed once per agent)
    ui = _unique(i)
    uj = _unique(j)
    fan = cfg.yield_fork != "stop" and lane is not None
    # forward extensions: the other's (to its fork), and the target's: the same, or with
    # fan one path per way on, each pair repeated per path of its target (``pair``)
    ua = uj if fan else _unique(np.concatenate([ui, uj]))
    fP, fT, fO = _extensions(ch, cfg, lane, ua, True, speed, heading)
    bP, bT, bO = _extensions(ch, cfg, lane, uj, False, speed, heading)
    rja = np.searchsorted(ua, j)
    rj = np.searchsorted(uj, j)
    pair = None
    if fan:
        gP, gT, gO, gown = _extensions(ch, cfg, lane, ui, True, speed, heading, fan=True)
        cnt = np.bincount(gown, minlength=len(ui))  # paths per target (>= 1)
        ru = np.searchsorted(ui, i)
        c = cnt[ru]
        n_pairs = len(i)
        pair = np.repeat(np.arange(n_pairs), c)
        path = np.repeat(np.cumsum(cnt)[ru] - c, c) + np.arange(int(c.sum())) \
            - np.repeat(np.cumsum(c) - c, c)
        i, j, rj, rja = i[pair], j[pair], rj[pair], rja[pair]
        fPi, fTi, fOi = gP[path], gT[path], gO[path]
    else:
        ri = np.searchsorted(ua, i)
        fPi, fTi, fOi = fP[ri], fT[ri], fO[ri]
    sP, sV, sT = _window_samples(ch, idx)
    n = len(idx)
    pi = np.concatenate([sP[i], fPi], 1)
    vi = np.concatenate([sV[i], fOi], 1)
    ti = np.concatenate([sT[i], fTi], 1)
    pj = np.concatenate([bP[rj], sP[j], fP[rja]], 1)
    j_ext = bP.shape[1] + n + 1  # pj's first column on the other's forward extension
    #   (past the anchor: its last observed point)
    vj = np.concatenate([bO[rj], sV[j], fO[rja]], 1)
    tj = np.concatenate([bT[rj], sT[j], fT[rja]], 1)
    b = cfg.yield_buffer

    # prune: bounding boxes (expanded by the buffer) must overlap
    def bbox(p, v):
        x = np.where(v, p[..., 0], np.nan)
        y = np.where(v, p[..., 1], np.nan)
        return np.nanmin(x, 1), np.nanmax(x, 1), np.nanmin(y, 1), np.nanmax(y, 1)

    ix0, ix1, iy0, iy1 = bbox(pi, vi)
    jx0, jx1, jy0, jy1 = bbox(pj, vj)
    ok = (ix1 + b >= jx0) & (jx1 + b >= ix0) & (iy1 + b >= jy0) & (jy1 + b >= iy0)
    if pair is not None:
        n_paths = np.bincount(pair, minlength=n_pairs)  # per pair, before pruning
        if cfg.yield_fork == "every":  # a pair with a path that never meets cannot yield
            ok &= (np.bincount(pair[ok], minlength=n_pairs) == n_paths)[pair]
    if not ok.any():
        return empty
    i, j, pi, vi, ti, pj, vj, tj = (x[ok] for x in (i, j, pi, vi, ti, pj, vj, tj))
    if pair is not None:
        pair = pair[ok]

    def arclen(p, v, e):
        seg = np.sqrt(((p[:, 1:] - p[:, :-1]) ** 2).sum(-1))
        seg = np.where(v[:, 1:] & v[:, :-1], seg, 0.0)
        cum = np.concatenate([np.zeros((len(p), 1)), np.cumsum(seg, 1)], 1)
        return cum[np.arange(len(p)), e]

    def meets(sel, prune: bool = True):
        """The tests below on rows ``sel`` (each row on its own): Yield per row, the
        target's and the other's arrival steps, and the intermediate values. The target's
        tests come first; with ``prune`` the other's run only on the rows that pass them
        (the others cannot yield; their other's values are left at 0 / False)."""
        i, j, pi, vi, ti, pj, vj, tj = (x[sel] for x in (i_, j_, pi_, vi_, ti_, pj_, vj_, tj_))
        Q = len(i)
        ar = np.arange(Q)
        # which points lie in the shared area: within the buffer of the other's path, or where
        # a segment crosses it (exact tests, only on blocks of segments whose boxes are near)
        bi, bj = _seg_blocks(pi, vi), _seg_blocks(pj, vj)
        ci, cj = _crossings(bi, bj, pi.shape[1], pj.shape[1])
        in_i = _near_path(pi, vi, bj, b)
        in_i[:, 1:] |= ci
        has_i = in_i.any(1)
        ei = np.argmax(in_i, 1)  # first point in the shared area
        ti_e = ti[ar, ei]  # window step (extrapolated outside the window)
        future = ti_e > t0
        pre_i = arclen(pi, vi, ei) > cfg.yield_prefix
        # the target slows on its approach (window steps before it reaches the area)
        W = window_steps(cfg.yield_slow_window, dt)
        se = np.minimum(np.ceil(ti_e), T - 1).astype(np.int64)
        tt = np.arange(T)[None, :]
        win = (tt >= (se - W)[:, None]) & (tt <= se[:, None]) & ch.valid[i]
        v = speed[i]
        runmax = np.maximum.accumulate(np.where(win, v, -np.inf), axis=1)
        drop = np.where(win, runmax - v, -np.inf).max(1)
        vmin = np.where(win, v, np.inf).min(1)
        slow_ok = (drop >= cfg.yield_min_slowdown) | (vmin < cfg.yield_stop_speed)
        # ... and it is slowest while it waits for the other: its least speed there comes
        # at most yield_wait_lag after the other reaches the area (the first step within
        # yield_stop_speed of that least speed, so that jitter while stopped cannot move it)
        slowest = np.argmax(win & (v <= vmin[:, None] + cfg.yield_stop_speed), 1)
        # the other's tests, on the rows still in question
        o = np.nonzero(has_i & future & pre_i & slow_ok)[0] if prune else ar
        has_j, pre_j, gap_ok, init_ok, wait_ok, moving_ok = (np.zeros(Q, bool)
                                                              for _ in range(6))
        tj_e, dstart = np.zeros(Q), np.zeros(Q, pi.dtype)
        if len(o):
            pio, vio, pjo, vjo, eio = pi[o], vi[o], pj[o], vj[o], ei[o]
            in_j = _near_path(pjo, vjo, tuple(x[o] for x in bi), b)
            in_j[:, 1:] |= cj[o]
            has_j[o] = in_j.any(1)
            ej = np.argmax(in_j, 1)
            tj_e[o] = tj[o, ej]
            gap_ok[o] = (ti_e[o] - tj_e[o]) * dt > cfg.yield_time_gap
            pre_j[o] = arclen(pjo, vjo, ej) > cfg.yield_prefix
            # the other's first point is far from the target's approach (segments before ei)
            ao = np.arange(len(o))
            fj = np.argmax(vjo, 1)
            pf = pjo[ao, fj]
            ds, _ = _point_seg(pf[:, None, 0], pf[:, None, 1], pio[:, :-1, 0], pio[:, :-1, 1],
                               pio[:, 1:, 0], pio[:, 1:, 1], False)
            ds = np.where(vio[:, 1:] & vio[:, :-1] & vjo[ao, fj][:, None], ds, big)
            before_e = np.arange(pi.shape[1] - 1)[None, :] < eio[:, None]
            dstart[o] = np.where(before_e, ds, big).min(1)
            init_ok[o] = dstart[o] > cfg.yield_initial_distance
            wait_ok[o] = slowest[o] <= tj_e[o] + cfg.yield_wait_lag / dt
            # an arrival only on the other's forward extension (past its last observed
            # step) counts if the other still moves then: its mean speed over its last
            # yield_other_moving seconds observed
            moving_ok[o] = True
            late = o[ej >= j_ext] if cfg.yield_other_moving > 0 else o[:0]
            if len(late):
                moving_ok[late] = _end_speed(ch, j[late], cfg.yield_other_moving) \
                    >= cfg.yield_stop_speed
        pre_ok = pre_i & pre_j
        y = has_i & has_j & gap_ok & future & pre_ok & init_ok & slow_ok & wait_ok & moving_ok
        return y, ti_e, tj_e, dict(i=i, j=j, has_i=has_i, has_j=has_j, si=ti_e, sj=tj_e,
                                   gap_ok=gap_ok, future=future, pre_ok=pre_ok,
                                   init_ok=init_ok, slow_ok=slow_ok, wait_ok=wait_ok,
                                   moving_ok=moving_ok,
                                   drop=drop, vmin=vmin, dstart=dstart, slowest=slowest)

    i_, j_, pi_, vi_, ti_, pj_, vj_, tj_ = i, j, pi, vi, ti, pj, vj, tj
    if pair is None or debug is not None or cfg.yield_fork != "every" or not _YIELD_TWO_PASS:
        y, ti_e, tj_e, dbg = meets(slice(None), prune=debug is None)
        if debug is not None:  # one row per (pair, path); ``pair``: its pair (None: one each)
            debug.update(dbg, pair=pair)
    else:
        # "every": the first path of each pair, then the other paths only of the pairs
        # that yield on it (the rest cannot yield on every path)
        head = np.concatenate([[True], pair[1:] != pair[:-1]])
        y = np.zeros(len(i), bool)
        ti_e, tj_e = np.zeros(len(i)), np.zeros(len(i))
        h = np.nonzero(head)[0]
        y[h], ti_e[h], tj_e[h], _ = meets(h)
        rest = np.nonzero(~head & y[h][np.cumsum(head) - 1])[0]
        if len(rest):
            y[rest], ti_e[rest], tj_e[rest], _ = meets(rest)
    r = np.nonzero(y)[0]
    if pair is not None and len(r):
        # the pair's verdict over its ways on: "any" (one yields) or "every" (each yields;
        # a path pruned above never meets the other's and so does not); the first
        # yielding path gives the segment
        if cfg.yield_fork == "every":
            r = r[(np.bincount(pair[r], minlength=len(n_paths)) == n_paths)[pair[r]]]
        r = r[np.concatenate([[True], pair[r][1:] != pair[r][:-1]])] if len(r) else r
    st = np.clip(np.floor(tj_e[r]), 0, T - 1).astype(np.int64)
    en = np.clip(np.ceil(ti_e[r]) - 1, 0, T - 1).astype(np.int64)
    return (i[r], st, np.maximum(en, st), np.full(len(r), TOK["Yield"], np.int16),
            ch.local[j[r]])
