"""The synthetic vocabulary's token codes and the typed configuration of every filter."""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...vocab.base import AGENT_TOKENS, SYNTHETIC_WORDS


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


