"""The synthetic-language filters on closed-form trajectories, the chain, the CLI, and the
real samples (AV2, WOMD, ScenarioNet) when the readers and ../shared/data/real exist."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nlcap.annotation import synthetic as syn
from nlcap.annotation.synthetic import SyntheticConfig, annotate, describe
from nlcap.scene import Lane, Scene, heading_from_positions, velocity_from_positions
from nlcap.vocab.base import SYNTHETIC_WORDS, SyntheticVocabulary

DT, T, NP = 0.1, 50, 20
T0 = NP - 1
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def make_scene(tracks, lanes=(), sid="s", dt=DT, n_past=NP, focal=0, valid=None):
    p = np.stack([np.asarray(t, np.float32) for t in tracks])
    v = np.ones(p.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    return Scene(sid, "test", dt, n_past, tuple(f"a{k}" for k in range(len(p))),
                 ("vehicle",) * len(p), p, heading_from_positions(p, v, n_past),
                 velocity_from_positions(p, v, dt, n_past), v, focal, tuple(lanes))


def integrate(speed, yaw_rate_deg, x0=(0.0, 0.0), yaw0=0.0, dt=DT):
    """Positions of a unicycle with per-step speed (m/s) and yaw rate (deg/s)."""
    n = len(speed)
    p = np.zeros((n, 2))
    p[0] = x0
    h = np.radians(yaw0)
    for t in range(1, n):
        h += np.radians(yaw_rate_deg[t]) * dt
        p[t] = p[t - 1] + speed[t] * dt * np.array([np.cos(h), np.sin(h)])
    return p


def line(v, y=0.0, x0=None, n=T, dt=DT, t0=T0):
    t = np.arange(n)
    x = v * (t - t0) * dt if x0 is None else x0 + v * t * dt
    return np.stack([x, np.full(n, y)], 1)


LANE0 = Lane("l0", np.array([[-300.0, 0.0], [300.0, 0.0]]), left_neighbor="l1")
LANE1 = Lane("l1", np.array([[-300.0, 3.5], [300.0, 3.5]]), right_neighbor="l0")


def seg_tokens(ann, s=0, a=0):
    return {t for t, *_ in ann.segments[s][a]}


# ------------------------------------------------------------------------ config
def test_config_units_and_validation():
    cfg = SyntheticConfig()
    # the paper's per-step thresholds at 10 Hz, in SI units
    assert cfg.fast_speed == pytest.approx(1.0 / 0.1)
    assert cfg.slow_speed == pytest.approx(0.05 / 0.1)
    assert cfg.accel == pytest.approx(0.04 / 0.1 ** 2)
    # turns: 17 deg/s over 0.7 s windows (the paper: 2 deg/step = 20 deg/s over 5 steps),
    # measured against SUMO (README); windows are SI, so their steps follow dt
    assert cfg.turn_rate == pytest.approx(17.0)
    assert syn.window_steps(cfg.turn_window, 0.1) == 7
    assert syn.window_steps(cfg.turn_window, 0.4) == 2
    with pytest.raises(ValueError, match="fast_speed"):
        SyntheticConfig(fast_speed=-1.0)
    with pytest.raises(ValueError, match="unknown settings"):
        SyntheticConfig.from_dict({"nope": 1})
    assert SyntheticConfig.from_dict(cfg.to_dict()) == cfg
    # a setting of the wrong type, as a hand-written JSON file may give it, is refused by
    # name ("false" would otherwise be true, "5" no number)
    for bad, msg in (({"use_lanes": "false"}, "use_lanes must be true or false"),
                     ({"yield_other_moving": False}, "yield_other_moving must be a number"),
                     ({"yield_buffer": "0.5"}, "yield_buffer must be a number"),
                     ({"yield_buffer": True}, "yield_buffer must be a number"),
                     ({"max_tokens": 8.0}, "max_tokens must be an integer"),
                     ({"chain": 1}, "chain must be a string")):
        with pytest.raises(ValueError, match=msg):
            SyntheticConfig.from_dict(bad)
    assert SyntheticConfig(yield_buffer=1).yield_buffer == 1  # an integer is a number
    # numpy scalars (from a computed grid) are taken, as Python values
    npc = SyntheticConfig(yield_buffer=np.float32(0.25), max_tokens=np.int64(6),
                          use_lanes=np.bool_(False))
    assert (npc.yield_buffer, npc.max_tokens, npc.use_lanes) == (0.25, 6, False)
    assert [type(x) for x in (npc.yield_buffer, npc.max_tokens, npc.use_lanes)] == \
        [float, int, bool]
    json.dumps(npc.to_dict())  # stored with the dataset


def test_segment_vocabulary_is_the_synthetic_words():
    words = set(syn.SEGMENT_TOKENS[1:]) | {"Agent#1", "Agent#2", "Agent#3", "Agent#4"}
    assert words == set(SYNTHETIC_WORDS) and len(SYNTHETIC_WORDS) == 16


# ------------------------------------------------------------------------ kinematics
@pytest.mark.parametrize("v,tok,other", [(12.0, "MoveFast", "MoveSlow"),
                                         (5.0, "MoveSlow", "MoveFast")])
def test_straight_constant_speed(v, tok, other):
    ann = annotate([make_scene([line(v)], [LANE0, LANE1])], return_segments=True)
    toks = seg_tokens(ann)
    assert {tok, "LaneKeep"} <= toks
    assert not toks & {other, "Stop", "TurnLeft", "TurnRight", "SpeedUp", "SlowDown",
                       "LaneChangeLeft", "LaneChangeRight"}
    # both segments span the whole future: the chain picks exactly one of them
    for tk, s, e, r in ann.segments[0][0]:
        assert (s, e, r) == (T0, T - 1, -1)
    assert ann.descriptions[0][0] in ([tok], ["LaneKeep"])
    assert ann.has_map == [True]


@pytest.mark.parametrize("sign,tok", [(1, "TurnLeft"), (-1, "TurnRight")])
def test_quarter_circle(sign, tok):
    v, r = 6.0, 10.0
    rate = np.degrees(v / r)  # 34 deg/s
    n_turn = int(round(90.0 / rate / DT))
    yr = np.zeros(T)
    yr[T0 + 2: T0 + 2 + n_turn] = sign * rate
    p = integrate(np.full(T, v), yr, x0=(-v * T0 * DT, 0.0))
    ann = annotate([make_scene([p])], return_segments=True)
    turns = [(s, e) for t, s, e, _ in ann.segments[0][0] if t == tok]
    assert len(turns) == 1
    s, e = turns[0]
    assert T0 + 2 <= s <= T0 + 8 and e >= T0 + n_turn - 6
    assert not seg_tokens(ann) & {"TurnLeft", "TurnRight"} - {tok}
    assert "LaneKeep" not in seg_tokens(ann)  # no map, no lane tokens
    assert ann.has_map == [False]


def test_stop_with_slow_down():
    t = np.arange(T)
    v = np.clip(8.0 - 5.0 * np.maximum(0, t - 22) * DT, 0, None)  # -5 m/s^2 from step 22
    x = np.cumsum(v * DT)
    p = np.stack([x - x[T0], np.zeros(T)], 1)
    ann = annotate([make_scene([p], [LANE0])], return_segments=True)
    segs = {t: (s, e) for t, s, e, _ in ann.segments[0][0]}
    assert "Stop" in segs and "SlowDown" in segs
    stop_at = T0 + 1 + int(np.argmax(v[T0 + 1:] < 0.5))
    assert abs(segs["Stop"][0] - stop_at) <= 2 and segs["Stop"][1] == T - 1
    assert segs["SlowDown"][0] < segs["Stop"][0]
    # the speed is the x, y norm: the official code's time column would hide the stop


def test_speed_up():
    t = np.arange(T)
    v = 2.0 + 5.0 * np.clip(t - 25, 0, 12) * DT  # +5 m/s^2 for 1.2 s
    x = np.cumsum(v * DT)
    ann = annotate([make_scene([np.stack([x - x[T0], 0 * x], 1)])], return_segments=True)
    assert "SpeedUp" in seg_tokens(ann) and "SlowDown" not in seg_tokens(ann)


@pytest.mark.parametrize("direction,tok", [(1, "LaneChangeLeft"), (-1, "LaneChangeRight")])
def test_lane_change_between_parallel_centerlines(direction, tok):
    t = np.arange(T)
    y0, y1 = (0.0, 3.5) if direction == 1 else (3.5, 0.0)
    ramp = (1 - np.cos(np.pi * (t - 25) / 15)) / 2
    lat = np.where(t < 25, y0, np.where(t > 40, y1, y0 + (y1 - y0) * ramp))
    p = np.stack([10.0 * (t - T0) * DT, lat], 1)
    ann = annotate([make_scene([p], [LANE0, LANE1])], return_segments=True)
    lane = [(tk, s, e) for tk, s, e, _ in ann.segments[0][0] if tk.startswith("Lane")]
    assert [x[0] for x in lane] == ["LaneKeep", tok, "LaneKeep"]
    switch = 25 + int(np.argmax(np.abs(lat[25:] - y0) > 1.75))
    assert abs(lane[1][1] - switch) <= 1
    # the chain orders by start: LaneKeep, the change, LaneKeep is one valid description
    descs = {tuple(d[0][0]) for d in (describe([make_scene([p], [LANE0, LANE1], sid=f"k{k}")],
                                                seed=k) for k in range(12))}
    assert ("LaneKeep", tok, "LaneKeep") in descs


def test_lane_change_under_way_at_the_end():
    t = np.arange(T)
    lat = np.clip((t - 30) * 0.09, 0, None)  # 1.7 m toward the left lane by the last step
    p = np.stack([10.0 * (t - T0) * DT, lat], 1)
    ann = annotate([make_scene([p], [LANE0, LANE1])], return_segments=True)
    lane = [(tk, s, e) for tk, s, e, _ in ann.segments[0][0] if tk.startswith("Lane")]
    assert lane[-1] == ("LaneChangeLeft", T - 1, T - 1)
    off = annotate([make_scene([p], [LANE0, LANE1])], SyntheticConfig(lane_change_end_offset=0),
                   return_segments=True)
    assert [x[0] for x in off.segments[0][0] if x[0].startswith("Lane")] == ["LaneKeep"]


def test_turn_at_the_end_of_the_window():
    yr = np.zeros(T)
    yr[T - 5:] = -70.0  # a right turn in the last 0.5 s (35 deg)
    p = integrate(np.full(T, 8.0), yr, x0=(-8.0 * T0 * DT, 0.0))
    assert "TurnRight" in seg_tokens(annotate([make_scene([p])], return_segments=True))
    full_windows = SyntheticConfig(edge_window=0)
    assert "TurnRight" not in seg_tokens(annotate([make_scene([p])], full_windows,
                                                  return_segments=True))


def test_lane_change_without_neighbour_links_uses_offsets():
    l0 = Lane("a", LANE0.centerline)
    l1 = Lane("b", LANE1.centerline)
    t = np.arange(T)
    lat = np.clip((t - 25) / 15, 0, 1) * 3.5
    p = np.stack([10.0 * (t - T0) * DT, lat], 1)
    ann = annotate([make_scene([p], [l0, l1])], return_segments=True)
    assert "LaneChangeLeft" in seg_tokens(ann) and "LaneChangeRight" not in seg_tokens(ann)


def test_successor_lanes_are_lane_keep():
    a = Lane("a", np.array([[-100.0, 0.0], [0.0, 0.0]]), successors=("b",))
    b = Lane("b", np.array([[0.0, 0.0], [100.0, 0.0]]), predecessors=("a",))
    ann = annotate([make_scene([line(12.0)], [a, b])], return_segments=True)
    lane = [tk for tk, *_ in ann.segments[0][0] if tk.startswith("Lane")]
    assert lane == ["LaneKeep"]


# ------------------------------------------------------------------------ interactions
def test_lane_graph_resolves_ids_within_the_lanes_own_scene():
    """Links resolve through the lane's own scene: an id another scene holds does not
    resolve, an id repeated within a scene resolves to its last lane there, unknown ids and
    None give -1; successors keep their order (the chunk-wide id table behind it)."""
    import itertools

    c = np.array([[0.0, 0.0], [1.0, 0.0]])

    class _S:
        def __init__(self, lanes):
            self.lanes = tuple(lanes)

    s0 = _S([Lane("a", c, successors=("b", "zz", "a"), left_neighbor="b"),
             Lane("b", c, predecessors=("a",), right_neighbor="q"),
             Lane("b", c, successors=("c",))])  # "b" twice: the last one (index 2)
    s1 = _S([Lane("c", c, successors=("b", "a"), left_neighbor=None, right_neighbor="c")])
    scenes = [s0, s1]
    nl = np.array([3, 1])
    lanes = list(itertools.chain.from_iterable(s.lanes for s in scenes))
    g = syn.lanes._LaneGraph(scenes, lanes, np.repeat(np.arange(2), nl), nl)
    succ = g.links("successors", np.arange(4))
    assert succ[0][succ[0] >= 0].tolist() == [2, 0]  # "b" -> last "b"; "zz" unknown
    assert (succ[2] < 0).all()  # "c" lives in the other scene
    assert (succ[3] < 0).all()  # "b", "a" are not in scene 1
    pred = g.links("predecessors", np.array([1]))
    assert pred[0][pred[0] >= 0].tolist() == [0]
    assert g.sides(np.arange(4)).tolist() == [[2, -1], [-1, -1], [-1, -1], [-1, 3]]


def test_follower_behind_leader():
    follower = line(10.0)
    leader = line(10.0) + np.array([15.0, 0.0])
    far = line(10.0) + np.array([35.0, 0.0])  # behind the leader: not the immediate one
    sc = make_scene([follower, leader, far], [LANE0, LANE1])
    ann = annotate([sc], return_segments=True)
    fol = [(s, e, r) for t, s, e, r in ann.segments[0][0] if t == "Follow"]
    assert fol == [(T0, T - 1, 1)]
    assert not [x for x in ann.segments[0][1] if x[0] == "Follow" and x[3] == 0]
    # agent 1 (the leader) is slot 2 of the focal's selection: "Follow Agent#2"
    found = set()
    for k in range(20):
        d = describe([make_scene([follower, leader, far], [LANE0, LANE1], sid=f"f{k}")])
        found |= {tuple(d[0][0])}
    assert ("Follow", "Agent#2") in found
    # without a map the corridor along the heading gives the same
    ann2 = annotate([make_scene([follower, leader])], return_segments=True)
    assert [(s, e, r) for t, s, e, r in ann2.segments[0][0] if t == "Follow"] == [(T0, T - 1, 1)]


def test_side_by_side_is_not_follow():
    a = line(1.3)
    b = line(1.3) + np.array([0.3, 0.7])
    ann = annotate([make_scene([a, b])], return_segments=True)
    assert "Follow" not in seg_tokens(ann)


def yield_scene():
    """Target along +x brakes before a crossing at the origin, waits, then goes; the other
    crosses along +y first."""
    xs, vel = [-30.0], 8.0
    for k in range(1, T):
        x = xs[-1]
        if 20 <= k < 36:
            rem = -6.0 - x
            vel = max(0.0, vel - (vel ** 2 / (2 * rem) if rem > 0.05 else vel / DT) * DT)
        elif k >= 36:
            vel = min(8.0, vel + 4.0 * DT)
        xs.append(x + vel * DT)
    target = np.stack([np.array(xs), np.zeros(T)], 1)
    other = np.stack([np.zeros(T), 8.0 * (np.arange(T) - 26) * DT], 1)
    return target, other


def test_yield_at_a_crossing():
    target, other = yield_scene()
    ann = annotate([make_scene([target, other])], return_segments=True)
    y = [(s, e, r) for t, s, e, r in ann.segments[0][0] if t == "Yield"]
    assert len(y) == 1 and y[0][2] == 1
    assert y[0][0] <= 26 <= y[0][1]
    assert not [x for x in ann.segments[0][1] if x[0] == "Yield"]  # the other does not yield
    # a target that does not slow down does not yield
    t2 = line(8.0, x0=-30.0)
    ann2 = annotate([make_scene([t2, other])], return_segments=True)
    assert "Yield" not in seg_tokens(ann2)


def test_yield_path_keeps_a_track_s_last_observed_point():
    """Paths are compared at ``yield_time_step`` (every second step here), but a track that
    ends between two sampled steps keeps its last observed point: the other is last seen
    0.4 m from the target's path (inside ``yield_buffer``), at step 25, one step after the
    sampled step 24, 1.2 m short of it."""
    target, other = yield_scene()
    other = other + np.array([0.0, 0.4])  # y = -1.2 at step 24, -0.4 at 25, 0.4 at 26

    def yields(end):
        valid = np.ones((2, T), bool)
        valid[1, end:] = False  # the other is occluded from step ``end`` on
        ann = annotate([make_scene([target, other], valid=valid)], return_segments=True)
        return [(s, r) for t, s, e, r in ann.segments[0][0] if t == "Yield"]

    assert yields(T) == yields(27) == [(26, 1)]  # reaches the area at step 26
    assert yields(26) == [(25, 1)]  # seen last at step 25, inside the area
    assert yields(25) == []  # seen last at step 24, 1.2 m short of the target's path


def test_window_samples_hold_first_and_last_observed_steps():
    """The helper behind that: a track's first and last valid steps take the place of the
    invalid sampled columns just before and after them; valid columns are never replaced."""
    p = line(5.0)
    valid = np.ones((3, T), bool)
    valid[2] = False  # never observed: no column
    valid[0, :7] = False  # first valid step 7 (not sampled: columns hold 6 and 8)
    valid[0, 31:] = False  # last valid step 30 (not sampled either: columns hold 28 and 32)
    valid[1, 41:] = False  # last valid step 40; first 0
    valid[1, 20] = False  # a gap inside the track, at a sampled step, is left as it is
    sc = make_scene([p, p + 1.0, p + 2.0], valid=valid)
    ch = syn.chunk._Chunk([sc], SyntheticConfig())
    idx = np.append(np.arange(0, T, 4), T - 1)  # steps 0, 4, ..., 48, 49
    P, V, Tm = syn.yielding._window_samples(ch, idx)
    assert not V[2].any() and (Tm[2] == idx).all()
    col = {int(s): c for c, s in enumerate(idx)}
    # agent 0: step 7 sits in the column of step 4, step 30 in that of step 32
    assert Tm[0, col[4]] == 7 and V[0, col[4]] and np.allclose(P[0, col[4]], ch.pos[0, 7])
    assert Tm[0, col[32]] == 30 and V[0, col[32]] and np.allclose(P[0, col[32]], ch.pos[0, 30])
    assert not V[0, col[0]] and not V[0, col[36]]
    assert V[0, col[8]] and Tm[0, col[8]] == 8  # valid samples stay
    # agent 1: step 40 is sampled (no change); the gap at 20 stays a gap
    assert (Tm[1] == idx).all() and (V[1] == valid[1, idx]).all() and not V[1, col[20]]


def test_yield_beyond_the_window_through_a_junction_lane():
    """The target stops inside the junction before the crossing point; its path meets the
    other's only along its junction lane (beyond the window): Yield needs the map."""
    a = Lane("A", np.array([[-100.0, 0.0], [-6.0, 0.0]]), successors=("I",))
    i_ = Lane("I", np.array([[-6.0, 0.0], [0.0, 0.0], [6.0, 0.0]]), is_intersection=True,
              predecessors=("A",), successors=("B",))
    b = Lane("B", np.array([[6.0, 0.0], [100.0, 0.0]]), predecessors=("I",))
    t = np.arange(T)
    v = np.clip(8.0 - 0.25 * np.maximum(t - 10, 0), 1.0, None)
    x = np.cumsum(v * DT)
    x = x - x[-1] - 3.0  # ends at x = -3, inside the junction lane
    target = np.stack([x, np.zeros(T)], 1)
    other = np.stack([np.full(T, 2.0), 8.0 * (t - 15) * DT], 1)  # crosses y = 0 at step 15
    ann = annotate([make_scene([target, other], [a, i_, b])], return_segments=True)
    assert [(tk, r) for tk, s, e, r in ann.segments[0][0] if tk == "Yield"] == [("Yield", 1)]
    ann = annotate([make_scene([target, other])], return_segments=True)  # no map
    assert "Yield" not in seg_tokens(ann)


def _junction_target():
    """A target that slows to 1 m/s and ends inside a junction lane at x = -3 (moving +x);
    the other crosses x = 2 going +y at step 15 (before the target can get there)."""
    t = np.arange(T)
    v = np.clip(8.0 - 0.25 * np.maximum(t - 10, 0), 1.0, None)
    x = np.cumsum(v * DT)
    x = x - x[-1] - 3.0
    target = np.stack([x, np.zeros(T)], 1)
    other = np.stack([np.full(T, 2.0), 8.0 * (t - 15) * DT], 1)
    return target, other


def test_yield_extension_follows_the_lane_running_the_agents_way():
    """Inside a junction the nearest lane may belong to another connection: here one
    running the opposite way through the target's last point (then turning off south)
    is nearer than the target's own straight lane (0.2 m off). The extension must start
    on the lane running the target's way, which meets the other's path."""
    a = Lane("A", np.array([[-100.0, 0.2], [-6.0, 0.2]]), successors=("I",))
    i_ = Lane("I", np.array([[-6.0, 0.2], [0.0, 0.2], [6.0, 0.2]]), is_intersection=True,
              predecessors=("A",), successors=("B",))
    b = Lane("B", np.array([[6.0, 0.2], [100.0, 0.2]]), predecessors=("I",))
    d = Lane("D", np.array([[6.0, 0.0], [-6.0, 0.0], [-6.0, -30.0]]), is_intersection=True)
    target, other = _junction_target()
    sc = make_scene([target, other], [a, i_, b, d])
    ann = annotate([sc], return_segments=True)
    assert [(tk, r) for tk, s, e, r in ann.segments[0][0] if tk == "Yield"] == [("Yield", 1)]
    # the start lane itself: I (index 1), not the nearer D (index 3) running the other way
    ch = syn.chunk._Chunk([sc], SyntheticConfig())
    lane = syn.lanes._lanes(ch, SyntheticConfig(), np.ones(2, bool), np.zeros((2, T), np.float32))
    g = syn.paths._start_lanes(ch, SyntheticConfig(), lane, np.array([0]), np.array([T - 1]),
                               np.zeros((2, T), np.float32))
    assert g.tolist() == [1]
    g = syn.paths._start_lanes(ch, SyntheticConfig(), lane, np.array([0]), np.array([T - 1]),
                               np.full((2, T), 180.0, np.float32))  # heading -x: D
    assert g.tolist() == [3]
    g = syn.paths._start_lanes(ch, SyntheticConfig(), lane, np.array([0]), np.array([T - 1]),
                               np.full((2, T), 90.0, np.float32))  # across both: none
    assert g.tolist() == [-1]


def test_yield_extension_from_a_lane_leading_into_a_junction():
    """A target waiting before the junction (on its incoming lane, whose only successor is
    the junction lane): the extension runs on through the junction and meets the other's
    path there."""
    a = Lane("A", np.array([[-100.0, 0.0], [-1.0, 0.0]]), successors=("I",))
    i_ = Lane("I", np.array([[-1.0, 0.0], [3.0, 0.0], [8.0, 0.0]]), is_intersection=True,
              predecessors=("A",), successors=("B",))
    b = Lane("B", np.array([[8.0, 0.0], [100.0, 0.0]]), predecessors=("I",))
    target, other = _junction_target()
    target = target - np.array([1.5, 0.0])  # ends at x = -4.5, still on A
    ann = annotate([make_scene([target, other], [a, i_, b])], return_segments=True)
    assert [(tk, r) for tk, s, e, r in ann.segments[0][0] if tk == "Yield"] == [("Yield", 1)]
    # the same lane leading nowhere near a junction: no extension, no Yield
    a2 = Lane("A", np.array([[-100.0, 0.0], [-1.0, 0.0]]), successors=("B",))
    b2 = Lane("B", np.array([[-1.0, 0.0], [100.0, 0.0]]), predecessors=("A",))
    ann = annotate([make_scene([target, other], [a2, b2])], return_segments=True)
    assert "Yield" not in seg_tokens(ann)


def test_yield_needs_the_target_slowest_while_it_waits():
    """The target's least speed on its approach must come at most ``yield_wait_lag`` after
    the other reaches the shared area: a target still slowing long after the other passed
    slows for its own reasons (a turn), not for the other."""
    a = Lane("A", np.array([[-100.0, 0.0], [-6.0, 0.0]]), successors=("I",))
    i_ = Lane("I", np.array([[-6.0, 0.0], [0.0, 0.0], [6.0, 0.0]]), is_intersection=True,
              predecessors=("A",), successors=("B",))
    b = Lane("B", np.array([[6.0, 0.0], [100.0, 0.0]]), predecessors=("I",))
    target, other = _junction_target()  # slowest from step 38 on; the other crosses at 15

    def yields(cfg, tr=target):
        ann = annotate([make_scene([tr, other], [a, i_, b])], cfg, return_segments=True)
        return [(tk, r) for tk, s, e, r in ann.segments[0][0] if tk == "Yield"]

    assert SyntheticConfig().yield_wait_lag == 3.0
    assert yields(SyntheticConfig()) == [("Yield", 1)]  # 2.1 s after the other
    assert yields(SyntheticConfig(yield_wait_lag=2.0)) == []
    # the same approach, slowing 1.5 s later: slowest near the end, 3.2 s after the other
    t = np.arange(T)
    v = np.clip(8.0 - 0.25 * np.maximum(t - 25, 0), 1.0, None)
    x = np.cumsum(v * DT)
    late = np.stack([x - x[-1] - 3.0, np.zeros(T)], 1)
    assert yields(SyntheticConfig(), late) == []
    assert yields(SyntheticConfig(yield_wait_lag=5.0), late) == [("Yield", 1)]


def test_yield_needs_an_extrapolated_other_to_be_moving():
    """An other that reaches the shared area only on its extension (past its last observed
    step) counts only if it is still moving then, at ``yield_stop_speed`` on average over
    its last ``yield_other_moving`` seconds: two vehicles standing at a red light, one
    nearer the crossing, are no yield yet. An other that got there inside the window counts
    however it ends."""
    a = Lane("A", np.array([[-100.0, 0.0], [-1.0, 0.0]]), successors=("I",))
    i_ = Lane("I", np.array([[-1.0, 0.0], [3.0, 0.0], [8.0, 0.0]]), is_intersection=True,
              predecessors=("A",), successors=("B",))
    b = Lane("B", np.array([[8.0, 0.0], [100.0, 0.0]]), predecessors=("I",))
    c = Lane("C", np.array([[2.0, -100.0], [2.0, -2.0]]), successors=("J",))
    j_ = Lane("J", np.array([[2.0, -2.0], [2.0, 3.0], [2.0, 8.0]]), is_intersection=True,
              predecessors=("C",), successors=("D",))
    d = Lane("D", np.array([[2.0, 8.0], [2.0, 100.0]]), predecessors=("J",))
    target, crossing = _junction_target()
    target = target - np.array([1.5, 0.0])  # ends at x = -4.5 on A, at 1 m/s
    t = np.arange(T)

    def other(v_end):  # up the x = 2 road, slowing to v_end, ending at y = -2.5 on C
        v = np.clip(8.0 - 0.4 * t, v_end, None)
        y = np.cumsum(v * DT)
        return np.stack([np.full(T, 2.0), y - y[-1] - 2.5], 1)

    def yields(cfg, track, end=T):
        valid = np.ones((2, T), bool)
        valid[1, end:] = False  # the other's track ends early (occluded)
        sc = make_scene([target, track], [a, i_, b, c, j_, d], valid=valid)
        ann = annotate([sc], cfg, return_segments=True)
        return [(tk, r) for tk, s, e, r in ann.segments[0][0] if tk == "Yield"]

    cfg = SyntheticConfig()
    assert cfg.yield_other_moving == 1.0 and cfg.yield_stop_speed == 0.5
    assert yields(cfg, other(1.0)) == [("Yield", 1)]  # still rolling into the junction
    assert yields(cfg, other(0.0)) == []  # standing at the line: it has not passed
    assert yields(SyntheticConfig(yield_other_moving=0.0), other(0.0)) == [("Yield", 1)]
    # the threshold is yield_stop_speed, on the mean speed of the last second
    assert yields(cfg, other(0.6)) == [("Yield", 1)]
    assert yields(cfg, other(0.4)) == []
    # a track that ends early: the extension starts at its last valid step, 1.5 s before
    # the window's end; standing there it is no yield though it "arrives" inside the window
    assert yields(cfg, other(0.0), end=35) == []
    assert yields(SyntheticConfig(yield_other_moving=0.0), other(0.0), end=35) == \
        [("Yield", 1)]
    assert yields(cfg, other(1.0), end=35) == [("Yield", 1)]
    # an other that crossed inside the window counts even if it stands still at the end
    stops = crossing.copy()
    stops[26:, 1] = stops[25, 1]  # crosses y = 0 at step 15, stands at y = 8 from step 25
    assert yields(cfg, crossing) == yields(cfg, stops) == [("Yield", 1)]


def _fork_scene(ways="SL"):
    """A target waiting at x = -4.5 on lane A, which forks into lanes ``ways``: S (straight)
    and L (left) both cross the other's path (x = 2, passed at step 15); R (a right turn)
    never comes near it; Q passes within about 0.9 m of the other's start, near enough for
    the box test but not to meet it; N is R's shape but not a junction lane."""
    lanes = {"S": Lane("S", np.array([[-1.0, 0.0], [3.0, 0.0], [8.0, 0.0]]),
                       is_intersection=True, predecessors=("A",)),
             "L": Lane("L", np.array([[-1.0, 0.0], [1.5, 0.5], [2.5, 3.0], [3.0, 10.0]]),
                       is_intersection=True, predecessors=("A",)),
             "R": Lane("R", np.array([[-1.0, 0.0], [-0.5, -3.0], [-0.5, -10.0]]),
                       is_intersection=True, predecessors=("A",)),
             "Q": Lane("Q", np.array([[-1.0, 0.0], [0.0, -10.0], [4.0, -18.0]]),
                       is_intersection=True, predecessors=("A",)),
             "N": Lane("N", np.array([[-1.0, 0.0], [-0.5, -3.0], [-0.5, -10.0]]),
                       predecessors=("A",))}
    a = Lane("A", np.array([[-100.0, 0.0], [-1.0, 0.0]]), successors=tuple(ways))
    target, other = _junction_target()
    target = target - np.array([1.5, 0.0])
    return make_scene([target, other], [a] + [lanes[w] for w in ways])


def test_yield_at_a_fork_ahead_of_the_stop_line():
    """A target waiting on a lane that forks into junction lanes: its way on is unknown.
    ``yield_fork="any"`` (the default) extends its path along each way and says Yield if
    one way meets the other's path after the other; ``"every"`` only if every way does;
    ``"stop"`` (the labeller before) ends the path at the fork: no Yield."""
    def yields(ways, fork):
        ann = annotate([_fork_scene(ways)], SyntheticConfig(yield_fork=fork),
                       return_segments=True)
        return [(tk, r) for tk, s, e, r in ann.segments[0][0] if tk == "Yield"]

    assert SyntheticConfig().yield_fork == "any"
    # both ways on cross the other's path
    assert yields("SL", "every") == yields("SL", "any") == [("Yield", 1)]
    assert yields("SL", "stop") == []
    # the right turn never comes near it
    assert yields("SLR", "every") == yields("RSL", "every") == []
    assert yields("SLR", "any") == yields("RSL", "any") == [("Yield", 1)]
    # a way that passes the box test but never meets the other's path
    assert yields("SQ", "every") == yields("QS", "every") == []
    assert yields("SQ", "any") == yields("QS", "any") == [("Yield", 1)]
    # a way on that is no junction lane is a way on all the same
    assert yields("SN", "every") == yields("NS", "every") == []
    assert yields("SN", "any") == [("Yield", 1)]
    for fork in syn.YIELD_FORKS:  # one way on (no fork): the settings agree
        assert yields("S", fork) == [("Yield", 1)]
    with pytest.raises(ValueError, match="yield_fork"):
        SyntheticConfig(yield_fork="all")


def test_yield_fork_every_in_two_passes_is_one_pass(sim_dataset, monkeypatch):
    """``every`` tests the first path of each pair, then the other paths only of the pairs
    that yield on it: the same segments as testing every path, on SUMO scenes and on forks
    where the first path yields and a later one does not (or does)."""
    from nlcap.data import load_scenes

    scenes = list(load_scenes(sim_dataset)) + [
        _fork_scene(w) for w in ("SL", "QS", "SQ", "LS", "SLR", "RSL", "LRS", "S", "R", "QSL",
                                 "SN", "RS")]
    cfg = SyntheticConfig(yield_fork="every")
    got = annotate(scenes, cfg, seed=2, return_segments=True)
    monkeypatch.setattr(syn.yielding, "_YIELD_TWO_PASS", False)
    want = annotate(scenes, cfg, seed=2, return_segments=True)
    assert got.segments == want.segments and got.descriptions == want.descriptions
    n = sum(tk == "Yield" for s in got.segments for a in s for tk, *_ in a)
    assert n >= 4  # the fork scenes' and SUMO's: the comparison is not vacuous


def _filters_bench():
    import importlib.util
    import sys

    name = "bench_filters"
    if name in sys.modules:
        return sys.modules[name]
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(name, root / "bench" / "filters.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def _sumo_scene(tracks, lanes, agents):
    sc = make_scene(tracks, lanes)
    meta = {"window_kind": "junction", "net": {"kind": "grid", "junction_type": "priority"},
            "agents": [{"vehicle_id": f"a{k}", "vtype": "car", "lane_changes": [],
                        "stops": [], "leader": [], **rec} for k, rec in enumerate(agents)]}
    return sc.replace(meta={"sumo": meta})


def test_bench_yield_truth_rules():
    """bench/filters.py: a SUMO yield record between connections whose lanes never meet
    (turns into parallel lanes 3.2 m apart) is don't care; between crossing connections it
    is a true Yield; a foe entering the junction while the target waits inside it is don't
    care (sumo.py records only foes that entered first)."""
    F = _filters_bench()
    cfg = SyntheticConfig()
    t = np.arange(T)
    # junction J: a's connection along y = 0, a parallel one at y = 3.2, a crossing one at x = 0
    lanes = [Lane(":J_0_0", np.array([[-10.0, 0.0], [10.0, 0.0]]), is_intersection=True),
             Lane(":J_1_0", np.array([[-10.0, 3.2], [10.0, 3.2]]), is_intersection=True),
             Lane(":J_2_0", np.array([[0.0, -10.0], [0.0, 10.0]]), is_intersection=True)]
    a = np.stack([-20.0 + 0.6 * t, np.zeros(T)], 1)  # in J (x >= -10) from step ~17
    par = np.stack([-14.0 + 0.8 * t, np.full(T, 3.2)], 1)
    cross = np.stack([np.zeros(T), -14.0 + 0.8 * t], 1)
    jun = lambda e, x: [[e, x, "straight", "J"]]  # noqa: E731
    for other, lanes_meet in ((par, False), (cross, True)):
        sc = _sumo_scene([a, other], lanes,
                         [{"junctions": jun(25, 49), "yields": [[25, "a1"]]},
                          {"junctions": jun(5, 30), "yields": []}])
        pos, dc = F.truth(sc, cfg)[0]
        assert (("Yield", 1) in pos) is lanes_meet
        assert (("Yield", 1) in dc) is not lanes_meet
    # the other enters J at 35, while the target (in J since 25) still waits inside
    sc = _sumo_scene([a, cross], lanes, [{"junctions": jun(25, 49), "yields": []},
                                         {"junctions": jun(35, 49), "yields": []}])
    pos, dc = F.truth(sc, cfg)[0]
    assert ("Yield", 1) in dc and ("Yield", 1) not in pos
    # ... or at the target's own entry step (sumo.py keeps only foes with s_o < s_t)
    sc = _sumo_scene([a, cross], lanes, [{"junctions": jun(25, 49), "yields": []},
                                         {"junctions": jun(25, 49), "yields": []}])
    pos, dc = F.truth(sc, cfg)[0]
    assert ("Yield", 1) in dc and ("Yield", 1) not in pos
    # ... but a foe that passed J before the target arrived, unrecorded, is a true negative
    sc = _sumo_scene([a, cross], lanes, [{"junctions": jun(25, 49), "yields": []},
                                         {"junctions": jun(5, 20), "yields": []}])
    pos, dc = F.truth(sc, cfg)[0]
    assert ("Yield", 1) not in dc and ("Yield", 1) not in pos
    # a target ending the window on a lane into J (its entry, and any record, come later)
    # while the other crosses J: don't care; driving away from J: a true negative
    inl = Lane("in", np.array([[-40.0, 0.0], [-10.0, 0.0]]), successors=(":J_0_0",))
    wait = np.stack([np.minimum(-30.0 + 0.6 * t, -12.0), np.zeros(T)], 1)
    away = np.stack([-12.0 - 0.6 * t, np.zeros(T)], 1)
    for tr, ahead in ((wait, True), (away, False)):
        sc = _sumo_scene([tr, cross], lanes + [inl], [{"junctions": [], "yields": []},
                                                      {"junctions": jun(10, 30), "yields": []}])
        pos, dc = F.truth(sc, cfg)[0]
        assert (("Yield", 1) in dc) is ahead and ("Yield", 1) not in pos


def test_sumo_records_yield_at_internal_waiting_point():
    """sumo.py: a left turn waiting at the end of the first part of its split internal lane
    (SUMO's internal junction) gives way to a vehicle on a foe lane of that waiting point;
    recorded at the step the foe is first seen there. No record when it did not slow, or for
    a vehicle on a lane that is not a foe of the waiting point."""
    from nlcap.sources import sumo as S

    pts = np.array([[0.0, 0.0], [1.0, 0.0]], np.float32)
    ids = [":J_2_0", ":J_12_0", ":J_7_0", ":J_9_0"]
    lanes = [Lane(x, pts, is_intersection=True) for x in ids]
    z = np.zeros((0, 2))
    net = S.NetInfo(lanes, {x: k for k, x in enumerate(ids)}, {}, {},
                    {x: ("J", "left", 2) for x in ids}, {}, z, z, np.zeros(0, np.int64),
                    wait_foes={":J_2_0": {":J_7_0"}})
    n = 40

    def chunk(speed0):
        lane = np.full((3, n), -1, np.int64)
        lane[0, 5:21], lane[0, 21:30] = 0, 1  # waits on the first part, then turns
        lane[1, 10:16] = 2  # a foe passes the waiting point
        lane[2, 8:14] = 3  # a vehicle on a lane that is not a foe of it
        speed = np.full((3, n), 8.0)
        speed[0, 5:21] = speed0
        f = np.zeros((3, n))
        return S.Chunk("grid", "priority", 0, net, ["t", "foe", "other"], ["car"] * 3, f, f, f,
                       speed, lane, np.full((3, n), -1), np.ones((3, n), bool))

    slow = np.linspace(6.0, 0.0, 16)
    assert S.chunk_events(chunk(slow)).yields[0] == [(10, 1)]
    assert S.chunk_events(chunk(np.full(16, 8.0))).yields[0] == []


# ------------------------------------------------------------------------ the chain
def many_scenes(n=40, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        v = rng.uniform(3, 14)
        p = line(v)
        p[:, 1] += rng.normal(0, 0.02, T)
        out.append(make_scene([p, line(v) + np.array([rng.uniform(8, 20), 0.0])],
                              [LANE0, LANE1], sid=f"m{k}"))
    return out


def test_seeded_determinism_and_batch_independence():
    sc = many_scenes()
    a = describe(sc, seed=5)
    assert describe(sc, seed=5) == a
    # a scene's description does not depend on the other scenes of its batch
    assert [describe([s], seed=5)[0] for s in sc[:8]] == a[:8]
    assert describe(sc, SyntheticConfig(chunk_scenes=7), seed=5) == a
    assert describe(sc, seed=5, workers=2) == a
    assert describe(sc, seed=6) != a  # ties broken differently with another seed
    # enough trajectories for a forked share (80 above run in one process)
    big = many_scenes(520, seed=1)
    assert len(syn.api._split_by_agents(list(range(520)), [2] * 520, 2)) == 2
    assert describe(big, seed=5, workers=2) == describe(big, seed=5)


def test_worker_shares_split_by_trajectories():
    """``workers`` splits scenes into consecutive shares of near-equal trajectories (so a
    few big real scenes are shared out as well as many small ones), and forks only where
    each share holds ``_SHARE_AGENTS`` (a pool costs more than labelling fewer); scenes
    of several time bases fork only where two shares are that big."""
    split = syn.api._split_by_agents
    assert syn.api._SHARE_AGENTS == 512
    assert split([0, 1, 2, 3], [94] * 4, 2) == [[0, 1, 2, 3]]  # 4 nuScenes-sized scenes
    assert split(list(range(8)), [94] * 8, 2) == [list(range(8))]  # 752: still one
    assert split(list(range(12)), [94] * 12, 2) == [list(range(6)), list(range(6, 12))]
    assert split(list(range(10)), [3] * 10, 2) == [list(range(10))]
    assert split(list(range(400)), [3] * 400, 2) == [list(range(200)), list(range(200, 400))]
    assert split(list(range(6)), [600] * 6, 3) == [[0, 1], [2, 3], [4, 5]]
    assert split([5, 7, 9, 11], [600, 1, 1, 600], 2) == [[5, 7], [9, 11]]  # nearest equal
    # lumpy scenes: a part left under _SHARE_AGENTS joins its smaller neighbour
    assert split([5, 7, 9], [2000, 1, 1], 2) == [[5, 7, 9]]
    assert split([5, 7], [1000, 30], 2) == [[5, 7]]
    assert split([0, 1, 2], [1000, 100, 2000], 3) == [[0, 1], [2]]
    assert split(list(range(5)), [600, 600, 100, 600, 600], 4) == [[0], [1], [2, 3], [4]]
    assert split([], [], 2) == []


def test_small_calls_do_not_fork(monkeypatch):
    """Scenes of two time bases make two shares of a few trajectories: no pool for them;
    enough trajectories for two shares of ``_SHARE_AGENTS`` do start one."""
    import multiprocessing

    calls = []
    real = multiprocessing.get_context

    def spy(method=None):
        calls.append(method)
        return real(method)

    monkeypatch.setattr(multiprocessing, "get_context", spy)
    a, b = many_scenes(6), many_scenes(6, seed=3)
    b = [make_scene(list(s.positions), [LANE0, LANE1], sid=f"b{k}", n_past=15)
         for k, s in enumerate(b)]
    want = describe(a + b)
    assert describe(a + b, workers=2) == want and calls == []
    big = many_scenes(520, seed=2)
    assert describe(big, workers=2) == describe(big) and calls == ["fork"]

def test_chain_is_ordered_non_overlapping_and_capped():
    sc = many_scenes(30, seed=1)
    cfg = SyntheticConfig(max_tokens=3)
    ann = annotate(sc, cfg, seed=0, return_segments=True)
    for s, descs in enumerate(ann.descriptions):
        for a, toks in enumerate(descs):
            assert len(toks) <= 3
            assert all(t in SYNTHETIC_WORDS for t in toks)
            for k, t in enumerate(toks):  # agent tokens only after Follow / Yield
                if t.startswith("Agent#"):
                    assert k > 0 and toks[k - 1] in ("Follow", "Yield")


def test_eligibility_reasons():
    static = line(0.05)  # 0.25 m in 5 s
    short_valid = np.zeros((1, T), bool)
    short_valid[0, 10:30] = True
    late = np.zeros((1, T), bool)
    late[0, 25:] = True
    late[0, :T0 - 5] = True
    moving = line(10.0)
    sc = [make_scene([moving, static], [LANE0]),
          make_scene([moving, moving + 30], valid=np.concatenate([np.ones((1, T), bool),
                                                                  short_valid]))]
    ann = annotate(sc)
    assert ann.reasons[0] == [0, syn.REASONS.index("static")]
    assert ann.descriptions[0][1] == []
    assert ann.reasons[1][1] == syn.REASONS.index("too_short")
    st = ann.stats()
    assert st["trajectories"] == 4 and st["with_description"] == 2
    assert st["reasons"]["static"] == 1 and st["reasons"]["too_short"] == 1
    assert st["scenes_without_map"] == 1


def test_oscillating_turns_get_no_description():
    t = np.arange(T)
    # left / right every 1.4 s (a turn needs two turn_window = 0.7 s windows)
    yr = np.where((t // 14) % 2 == 0, 40.0, -40.0)
    p = integrate(np.full(T, 8.0), yr, x0=(-8.0 * T0 * DT, 0.0))
    ann = annotate([make_scene([p])], return_segments=True)
    turns = [x[0] for x in ann.segments[0][0] if x[0].startswith("Turn")]
    assert turns == ["TurnRight", "TurnLeft", "TurnRight"]  # two reversals
    assert ann.reasons[0][0] == 0  # allowed by the default max_reversals = 2
    ann = annotate([make_scene([p])], SyntheticConfig(max_reversals=1))
    assert ann.reasons[0][0] == syn.REASONS.index("oscillating")
    assert ann.descriptions[0][0] == []


def test_other_sampling_rate():
    # ETH/UCY-like: 2.5 Hz, 8 past + 12 future, a pedestrian at 1.3 m/s turning left
    dt, n, npast = 0.4, 20, 8
    yr = np.zeros(n)
    yr[9:15] = 30.0
    p = integrate(np.full(n, 1.3), yr, dt=dt)
    ann = annotate([make_scene([p], dt=dt, n_past=npast)], return_segments=True)
    toks = seg_tokens(ann)
    assert "MoveSlow" in toks and "TurnLeft" in toks and "MoveFast" not in toks


def test_selection_slots_match_select_agents():
    from nlcap.data import select_agents

    rng = np.random.default_rng(3)
    scenes = []
    for k in range(25):
        a = int(rng.integers(1, 8))
        tracks = [line(5.0) + rng.normal(0, 20, 2) for _ in range(a)]
        valid = rng.random((a, T)) > 0.2
        f = int(rng.integers(0, a))
        valid[f, T0] = True
        scenes.append(make_scene(tracks, valid=valid, focal=f, sid=f"sel{k}"))
    ch = syn.chunk._Chunk(scenes, SyntheticConfig())
    for k, s in enumerate(scenes):
        sel = select_agents(s, 4)
        slots = ch.slot[ch.agent_off[k]: ch.agent_off[k + 1]]
        assert [int(np.nonzero(slots == q)[0][0]) for q in range(len(sel))] == sel
        assert (slots >= 0).sum() == len(sel)


def test_description_ids_layout():
    vocab = SyntheticVocabulary()
    sc = make_scene([line(10.0), line(10.0) + np.array([15.0, 0.0])], [LANE0])
    ids = syn.description_ids(sc, [["Follow", "Agent#2"], []], vocab, max_len=10)
    assert ids.shape == (2, 10)
    assert ids[0].tolist()[:4] == [vocab.bos_id, vocab.stoi["Follow"], vocab.stoi["Agent#2"],
                                   vocab.eos_id]
    assert (ids[0, 4:] == vocab.pad_id).all() and (ids[1] == vocab.pad_id).all()
    with pytest.raises(ValueError, match="2 agents"):
        syn.description_ids(sc, [[]], vocab)


# ------------------------------------------------------------------------ CLI
def test_cli_annotate_and_stats(tmp_path, capsys):
    from nlcap.cli import main
    from nlcap.data import load_scenes, write_scenes

    target, other = yield_scene()
    scenes = many_scenes(6) + [make_scene([target, other], sid="y")]
    d = tmp_path / "ds"
    write_scenes(scenes, d)
    assert main(["stats", str(d), "--json"]) == 1  # not annotated yet
    assert "nlcap annotate" in capsys.readouterr().err
    assert main(["annotate", str(d), "--seed", "2"]) == 0
    capsys.readouterr()
    ds = load_scenes(d)
    col = ds.column("descriptions")
    assert len(col) == len(scenes) and [len(c) for c in col] == [s.n_agents for s in scenes]
    assert col == describe(scenes, seed=2)
    assert ds.summary["synthetic"]["seed"] == 2
    png = tmp_path / "tok.png"
    assert main(["stats", str(d), "--json", "--plot", str(png)]) == 0
    st = json.loads(capsys.readouterr().out)
    for k in ("trajectories", "with_description", "referring_to_agents", "avg_tokens",
              "vocab_size", "token_counts"):
        assert k in st
    assert st["trajectories"] == sum(s.n_agents for s in scenes)
    assert st["vocab_size"] == 16 and set(st["token_counts"]) == set(SYNTHETIC_WORDS)
    assert st["scenes_without_map"] == 1
    assert png.stat().st_size > 1000
    bad = tmp_path / "bad.json"
    bad.write_text('{"fast_speed": -3}')
    assert main(["annotate", str(d), "--config", str(bad)]) == 2
    assert main(["annotate", str(tmp_path / "missing")]) == 1


def test_annotate_dataset_is_annotate_for_any_workers_and_batch(sim_dataset, tmp_path, capsys,
                                                                monkeypatch):
    """Reading and labelling in forked workers, a batch of rows at a time, gives what
    :func:`annotate` gives on the whole list; so does ``nlcap annotate --workers``."""
    import shutil

    from nlcap.cli import main
    from nlcap.data import load_scenes

    monkeypatch.setattr(syn.api, "_DS_SHARE_AGENTS", 1)  # fork however small the dataset
    ds = load_scenes(sim_dataset)
    want = annotate(list(ds), seed=3)
    seen = []
    for workers, batch in ((1, 2048), (1, 7), (2, 7), (3, 16), (2, 4096)):
        got = syn.annotate_dataset(ds, seed=3, workers=workers, batch=batch,
                                   progress=seen.append)
        assert got.descriptions == want.descriptions, (workers, batch)
        assert got.reasons == want.reasons and got.has_map == want.has_map
        assert seen[-1] == len(ds)
    assert seen[1:10] == [7, 14, 21, 28, 35, 42, 49, 56, 60]  # one call per batch, in order
    d = tmp_path / "ds"
    shutil.copytree(sim_dataset, d)
    assert main(["annotate", str(d), "--seed", "3", "--workers", "2"]) == 0
    capsys.readouterr()
    assert load_scenes(d).column("descriptions") == want.descriptions
    with pytest.raises(SystemExit) as e:  # argparse: not a worker count
        main(["annotate", str(d), "--workers", "0"])
    assert e.value.code == 2 and "--workers: expected a positive integer" in \
        capsys.readouterr().err


def test_annotate_dataset_forks_only_for_shares_worth_it(sim_dataset, monkeypatch):
    """``annotate_dataset`` forks only where each worker gets ``_DS_SHARE_AGENTS``
    trajectories (of the dataset's ``n_agents`` column) or more; fewer workers where the
    dataset holds too few for all of them."""
    import multiprocessing

    from nlcap.data import load_scenes

    pools = []  # the processes of each pool started
    real = multiprocessing.get_context

    class Ctx:
        def __init__(self, ctx):
            self.ctx = ctx

        def Pool(self, processes=None):  # noqa: N802 (multiprocessing's name)
            pools.append(processes)
            return self.ctx.Pool(processes)

    monkeypatch.setattr(multiprocessing, "get_context", lambda method=None: Ctx(real(method)))
    ds = load_scenes(sim_dataset)
    n = sum(ds.column("n_agents"))
    assert syn.api._dataset_agents(ds) == n and syn.api._DS_SHARE_AGENTS == 1024 > n
    want = syn.annotate_dataset(ds, seed=3).descriptions
    assert syn.annotate_dataset(ds, seed=3, workers=2).descriptions == want
    assert pools == []  # too few trajectories: one process
    monkeypatch.setattr(syn.api, "_DS_SHARE_AGENTS", n // 2 + 1)  # not two whole shares
    assert syn.annotate_dataset(ds, seed=3, workers=3).descriptions == want
    assert pools == []
    monkeypatch.setattr(syn.api, "_DS_SHARE_AGENTS", n // 2)  # two shares' worth
    assert syn.annotate_dataset(ds, seed=3, workers=3).descriptions == want
    assert pools == [2]  # 3 asked for, 2 started
    monkeypatch.setattr(syn.api, "_DS_SHARE_AGENTS", 1)
    assert syn.annotate_dataset(ds, seed=3, workers=3).descriptions == want
    assert pools == [2, 3]


class _BadRowDataset:
    """A dataset whose row 9 cannot be read (as the Arrow decoder reports one)."""

    def __init__(self, scenes):
        self._scenes = scenes

    def __len__(self):
        return len(self._scenes)

    def scenes(self, rows):
        from nlcap.scene import SceneError

        rows = list(rows)
        if 9 in rows:
            raise SceneError("ds: row 9, scene 'x': focal index 7 outside 0..1")
        return [self._scenes[r] for r in rows]


@pytest.mark.parametrize("workers", [1, 2])
def test_annotate_dataset_reports_the_row_it_cannot_read(workers):
    from nlcap.scene import SceneError

    ds = _BadRowDataset(many_scenes(12))
    with pytest.raises(SceneError, match="ds: row 9, scene 'x'"):
        syn.annotate_dataset(ds, workers=workers, batch=4)
    with pytest.raises(ValueError, match="batch must be >= 1"):
        syn.annotate_dataset(ds, batch=0)


# ------------------------------------------------------------------------ real samples
REAL_SOURCES = [("argoverse2", "argoverse2"), ("womd", "womd"), ("scenarionet", "scenarionet")]


@pytest.mark.parametrize("name,sub", REAL_SOURCES)
def test_real_samples(name, sub, capsys, tmp_path):
    if not (REAL / sub).is_dir():
        pytest.skip(f"real data sample missing: {REAL / sub}")
    try:
        from nlcap.sources import get_reader

        reader = get_reader(name)
    except (ImportError, KeyError) as e:
        pytest.skip(f"reader {name!r} not available: {e}")
    scenes = list(reader.scenes(REAL / sub))
    assert scenes
    ann = annotate(scenes, return_segments=True)
    st = ann.stats()
    with capsys.disabled():
        print(f"\n{name}: {json.dumps({k: v for k, v in st.items() if k != 'token_counts'})}"
              f"\n  tokens: { {k: v for k, v in st['token_counts'].items() if v} }")
    assert st["trajectories"] == sum(s.n_agents for s in scenes)
    assert st["with_description"] > 0
    assert all(m for m in ann.has_map)  # these samples carry lanes
    assert st["token_counts"]["LaneKeep"] > 0
    # stored and read back, then read and labelled by two forked workers: the same labels
    from nlcap.data import load_scenes, write_scenes

    write_scenes(scenes, tmp_path / "ds")
    syn.api._DS_SHARE_AGENTS, keep = 1, syn.api._DS_SHARE_AGENTS  # fork for these few scenes
    try:
        got = syn.annotate_dataset(load_scenes(tmp_path / "ds"), workers=2, batch=2)
    finally:
        syn.api._DS_SHARE_AGENTS = keep
    assert got.descriptions == ann.descriptions and got.reasons == ann.reasons


def test_families_chain_keeps_concurrent_words_and_caps():
    from nlcap.annotation.synthetic import FAMILIES

    sc = many_scenes(30, seed=1)
    paper = annotate(sc, SyntheticConfig(), seed=0, return_segments=True)
    fam = describe(sc, SyntheticConfig(chain="families"), seed=0)
    family_of = {t: f for f, toks in enumerate(FAMILIES) for t in toks}
    longer = 0
    for s, descs in enumerate(fam):
        for a, toks in enumerate(descs):
            words = [t for t in toks if not t.startswith("Agent#")]
            assert len(toks) <= 8
            # every family with a segment after t = 0 has a word, where the cap allows
            # (interaction segments may name agents outside the selection: not checked)
            segs = [x for x in paper.segments[s][a]
                    if family_of[x[0]] != 4 and x[2] > sc[s].n_past - 1]
            if toks and len(segs) + 2 <= 8:
                assert {family_of[w] for w in words} >= {family_of[x[0]] for x in segs}
            longer += len(toks) > len(paper.descriptions[s][a])
            for k, t in enumerate(toks):
                if t.startswith("Agent#"):
                    assert k > 0 and toks[k - 1] in ("Follow", "Yield")
    assert longer > 0  # concurrent words are kept where the paper's chain drops them
    # the same seed, the same words; the cap stops at the first word that does not fit
    assert describe(sc, SyntheticConfig(chain="families"), seed=0) == fam
    capped = describe(sc, SyntheticConfig(chain="families", max_tokens=3), seed=0)
    for d3, d8 in zip(capped, fam):
        for t3, t8 in zip(d3, d8):
            assert len(t3) <= 3 and t8[:len(t3)] == t3
    with pytest.raises(ValueError, match="chain"):
        SyntheticConfig(chain="all")


def test_window_stats_equal_the_plain_gathers():
    """``_wmean_std`` takes the before-window statistics of step s >= w from the after
    window of step s - w; they must equal, bit for bit, the plain computation (prefix sums
    gathered at each step's window ends), including windows cut by either end, w >= T and
    invalid steps."""
    rng = np.random.default_rng(3)
    for t in (1, 2, 5, 8, 50, 91):
        for w in (1, 3, 5, 8, 120):
            for edge in (None, 1, 3):
                x = (rng.normal(size=(17, t)) * 5).astype(np.float32)
                ok = rng.random((17, t)) > 0.15
                e = w if edge is None else max(1, min(edge, w))
                xv = np.where(ok, x, 0.0).astype(np.float64)
                c1 = np.concatenate([np.zeros((17, 1)), np.cumsum(xv, 1)], 1)
                c2 = np.concatenate([np.zeros((17, 1)), np.cumsum(xv * xv, 1)], 1)
                cb = np.concatenate([np.zeros((17, 1), np.int32),
                                     np.cumsum(ok, 1, dtype=np.int32)], 1)
                s = np.arange(t)
                want = []
                okw = np.ones((17, t), bool)
                for a, b, need in ((np.clip(s - w, 0, t), s, np.where(s - w >= 0, w, e)),
                                   (s, np.clip(s + w, 0, t), np.where(s + w <= t, w, e))):
                    cnt = cb[:, b] - cb[:, a]
                    m = (c1[:, b] - c1[:, a]) / np.maximum(cnt, 1)
                    var = np.maximum((c2[:, b] - c2[:, a]) / np.maximum(cnt, 1) - m * m, 0.0)
                    want += [m, np.sqrt(var)]
                    okw &= (cnt == (b - a)[None]) & (cnt >= need[None])
                got = syn.ops._wmean_std(x, ok, w, edge)
                for g, ref in zip(got, want + [okw]):
                    assert g.dtype == ref.dtype and np.array_equal(g, ref), (t, w, edge)


@pytest.mark.parametrize("block_rows", [4096, 7, 1])
def test_group_min_dist_is_the_min_over_all_pairs(monkeypatch, block_rows):
    """Distances taken a block of groups at a time (groups larger than a block are a block
    of their own) are, bit for bit, the minima over all pairs' distances, and the signed
    offsets those of the nearest segment, as computed over all pairs at once."""
    monkeypatch.setattr(syn.ops, "_GROUP_ROWS", block_rows)
    rng = np.random.default_rng(11)
    n_pts, T = 9, 13
    px = rng.uniform(-20, 20, (n_pts, T)).astype(np.float32)
    py = rng.uniform(-20, 20, (n_pts, T)).astype(np.float32)
    valid = rng.random((n_pts, T)) > 0.2
    gsize = rng.choice([1, 2, 3, 9, 30], 40)  # short lanes and long, densely sampled ones
    gstart = np.cumsum(gsize) - gsize
    P = int(gsize.sum())
    take = np.repeat(rng.integers(0, n_pts, len(gsize)), gsize)
    sa = rng.uniform(-20, 20, (P, 2)).astype(np.float32)
    sb = sa + rng.uniform(-3, 3, (P, 2)).astype(np.float32)
    sb[::17] = sa[::17]  # zero-length segments too
    big = np.float32(1e9)
    side_of = rng.random(len(gsize)) > 0.5
    D, Sd = syn.ops._group_min_dist(px, py, sa, sb, take, valid, big, gstart, gsize,
                                    side_of=side_of)
    dd = syn.ops._point_dist_rows(px, py, sa[:, 0], sa[:, 1], sb[:, 0], sb[:, 1], take=take,
                                  valid=valid, fill=big)
    assert np.array_equal(D, np.minimum.reduceat(dd, gstart, axis=0))
    ex, ey = (sb - sa)[:, 0:1], (sb - sa)[:, 1:2]
    side = ex * (py[take] - sa[:, 1:2]) - ey * (px[take] - sa[:, 0:1])
    want = np.maximum.reduceat(np.where(dd <= np.repeat(D, gsize, axis=0),
                                        np.sign(side) * dd, -big), gstart, axis=0)
    assert np.array_equal(Sd[side_of], want[side_of])
    assert not Sd[~side_of].any() and (Sd[side_of] != 0).any()
    D2, Sd2 = syn.ops._group_min_dist(px, py, sa, sb, take, valid, big, gstart, gsize)
    assert np.array_equal(D2, D) and not Sd2.any()


def test_candidate_segments_equal_the_all_pairs_box_test():
    """The lane-first search returns exactly the (agent, segment) pairs, in the same order,
    that crossing every agent with every segment of its scene and testing boxes gives."""
    rng = np.random.default_rng(5)
    n_scenes = 4
    npts = rng.integers(0, 7, 30)  # some lanes without points or with one point
    npts[:3] = (0, 1, 5)
    lane_scene = np.sort(rng.integers(0, n_scenes, len(npts)))
    pts = rng.uniform(-50, 50, (int(npts.sum()), 2)).astype(np.float32)
    last = np.cumsum(npts) - 1
    is_seg = np.ones(len(pts), bool)
    is_seg[last[npts > 0]] = False
    si = np.nonzero(is_seg)[0]
    sa, sb = pts[si], pts[si + 1]
    seg_scene = lane_scene[np.repeat(np.arange(len(npts)), npts)[si]]
    sbox = (np.minimum(sa[:, 0], sb[:, 0]), np.maximum(sa[:, 0], sb[:, 0]),
            np.minimum(sa[:, 1], sb[:, 1]), np.maximum(sa[:, 1], sb[:, 1]))
    agent_scene = rng.integers(0, n_scenes, 25)
    c = rng.uniform(-50, 50, (25, 2))
    half = rng.uniform(0, 20, (25, 2))
    abox = (c[:, 0] - half[:, 0], c[:, 0] + half[:, 0], c[:, 1] - half[:, 1], c[:, 1] + half[:, 1])
    li, ri = syn.ops._cross_groups(agent_scene, seg_scene, n_scenes)
    ok = ((sbox[1][ri] >= abox[0][li]) & (sbox[0][ri] <= abox[1][li])
          & (sbox[3][ri] >= abox[2][li]) & (sbox[2][ri] <= abox[3][li]))
    want_l, want_r = li[ok], ri[ok]
    got_l, got_r = syn.ops._candidate_segments(agent_scene, abox, lane_scene, npts, pts, sbox,
                                               n_scenes)
    assert len(want_l) > 20  # the boxes do meet
    assert np.array_equal(got_l, want_l) and np.array_equal(got_r, want_r)
