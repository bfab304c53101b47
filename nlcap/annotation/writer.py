"""Machine-written English captions for scenes, in the caption CSV schema.

``nlcap captions write DIR --out CSV`` describes the future (the steps after t = 0) of each
selected agent (:func:`nlcap.data.select_agents`) of every scene in plain English, so that the
natural-vocabulary pipeline can run end to end on simulated data:

* Scenes from the SUMO source carry the simulator's ground truth in ``scene.meta["sumo"]``
  (lane changes, junction passages with their turn direction, stops, the leader vehicle per
  step, yields; see the SUMO reader). The writer turns those events into clauses.
* Scenes without it (real datasets) are described from the trajectory geometry: speed
  profile, heading change (turns, U-turns), lateral offset without a heading change (lane
  changes), stops, and a selected agent driving ahead on the same heading (following).

Each caption is one sentence built from phrase banks (several paraphrases per manoeuvre),
connectives ("then", "before", "while", "after", "because", "as", "finally") and references
to other agents: "agent K" with K the 1-based index of that agent in the scene's agent order
(the caption contract; the importer maps it to the agent's slot), or "an agent" / "another
car" for vehicles outside the selection. Every row is labelled machine-written: its
``annotator`` is :data:`WRITER`. The text depends only on ``(seed, scenario_id, track_id,
paraphrase number)``: the same seed gives the same file.
"""

from __future__ import annotations

import csv
import hashlib
import math
import os
import random
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

WRITER = "machine:nlcap-writer/1"
LANEKEEP_STEP = 10 ** 6
CSV_COLUMNS = ("scenario_id", "track_id", "caption", "annotator", "start_time", "end_time")

# ---------------------------------------------------------------------------- phrase banks
# (third person, gerund); {X} = an agent reference, {J} = a junction noun phrase.
P = dict[str, list[tuple[str, str]]]
PHRASES: P = {
    "slow": [("slows down", "slowing down"), ("decelerates", "decelerating"),
             ("brakes", "braking"), ("reduces its speed", "reducing its speed"),
             ("eases off", "easing off"), ("loses speed", "losing speed"),
             ("lowers its speed", "lowering its speed")],
    "speedup": [("speeds up", "speeding up"), ("accelerates", "accelerating"),
                ("picks up speed", "picking up speed"), ("gains speed", "gaining speed"),
                ("increases its speed", "increasing its speed")],
    "steady": [("keeps a steady speed", "keeping a steady speed"),
               ("holds its speed", "holding its speed"), ("cruises along", "cruising along"),
               ("maintains a constant speed", "maintaining a constant speed"),
               ("drives at an even pace", "driving at an even pace"),
               ("carries on at the same speed", "carrying on at the same speed")],
    "fast": [("drives fast", "driving fast"), ("moves quickly", "moving quickly"),
             ("travels at high speed", "traveling at high speed"),
             ("speeds along", "speeding along"), ("goes fast", "going fast")],
    "slowly": [("moves slowly", "moving slowly"), ("creeps forward", "creeping forward"),
               ("crawls along", "crawling along"), ("rolls slowly", "rolling slowly"),
               ("inches ahead", "inching ahead")],
    "stop": [("stops", "stopping"), ("comes to a stop", "coming to a stop"),
             ("comes to a halt", "coming to a halt"), ("pulls up", "pulling up"),
             ("halts", "halting"), ("brakes to a stop", "braking to a stop")],
    "stopped": [("stays stopped", "staying stopped"),
                ("remains stationary", "remaining stationary"), ("waits", "waiting"),
                ("stands still", "standing still"), ("stays put", "staying put"),
                ("remains at a standstill", "remaining at a standstill")],
    "pull_away": [("pulls away", "pulling away"), ("starts moving again", "starting to move again"),
                  ("sets off", "setting off"), ("drives off", "driving off"),
                  ("moves off", "moving off")],
    "left": [("turns left", "turning left"), ("makes a left turn", "making a left turn"),
             ("takes a left", "taking a left"), ("goes left", "going left"),
             ("turns to the left", "turning to the left"), ("swings left", "swinging left")],
    "right": [("turns right", "turning right"), ("makes a right turn", "making a right turn"),
              ("takes a right", "taking a right"), ("goes right", "going right"),
              ("turns to the right", "turning to the right"), ("swings right", "swinging right")],
    "uturn": [("makes a u-turn", "making a u-turn"), ("turns around", "turning around"),
              ("does a u-turn", "doing a u-turn"), ("turns back", "turning back")],
    "straight": [("goes straight through {J}", "going straight through {J}"),
                 ("drives straight across {J}", "driving straight across {J}"),
                 ("continues straight over {J}", "continuing straight over {J}"),
                 ("crosses {J}", "crossing {J}"),
                 ("passes straight through {J}", "passing straight through {J}")],
    "lc_left": [("changes to the left lane", "changing to the left lane"),
                ("moves into the left lane", "moving into the left lane"),
                ("switches one lane to the left", "switching one lane to the left"),
                ("merges into the lane on its left", "merging into the lane on its left"),
                ("shifts over to the left", "shifting over to the left")],
    "lc_right": [("changes to the right lane", "changing to the right lane"),
                 ("moves into the right lane", "moving into the right lane"),
                 ("switches one lane to the right", "switching one lane to the right"),
                 ("merges into the lane on its right", "merging into the lane on its right"),
                 ("shifts over to the right", "shifting over to the right")],
    "follow": [("follows {X}", "following {X}"), ("drives behind {X}", "driving behind {X}"),
               ("stays behind {X}", "staying behind {X}"), ("trails {X}", "trailing {X}"),
               ("keeps following {X}", "following {X}")],
    "yield": [("yields to {X}", "yielding to {X}"), ("gives way to {X}", "giving way to {X}"),
              ("waits for {X} to pass", "waiting for {X} to pass"),
              ("lets {X} go first", "letting {X} go first"),
              ("lets {X} cross first", "letting {X} cross first")],
    "lanekeep": [("stays in its lane", "staying in its lane"),
                 ("keeps its lane", "keeping its lane"),
                 ("remains in the same lane", "remaining in the same lane"),
                 ("keeps to its lane", "keeping to its lane"),
                 ("holds its lane", "holding its lane")],
    "walk": [("walks on", "walking on"), ("keeps walking", "walking"),
             ("walks at a steady pace", "walking at a steady pace"), ("strolls", "strolling")],
}
#: a turn already under way at t = 0 is narrated only if the heading still changes by this
#: much (degrees) until its end (as bench/filters.py scores turns)
TURN_MIN_DEG = 30.0


def _heading_change(scene, i: int, a: int, b: int) -> float:
    """Agent ``i``'s heading change from step ``a`` to ``b`` in degrees (unwrapped; left
    positive), over its valid steps."""
    v = np.flatnonzero(scene.valid[i, a: b + 1]) + a
    if len(v) < 2:
        return 0.0
    h = np.unwrap(np.asarray(scene.heading[i, v], np.float64))
    return float(np.degrees(h[-1] - h[0]))


SMALL = ["gently", "gradually", "slightly", "a little", "smoothly"]
BIG = ["sharply", "hard", "strongly", "quickly", "abruptly"]
TURN_TAILS = ["at {J}", "at {J}", "onto the next road", "into the side street", ""]
JUNCTIONS = {
    "traffic_light": ["the traffic lights", "the signalized intersection", "the lights",
                      "the intersection"],
    "default": ["the junction", "the intersection", "the crossroads", "the crossing",
                "the next junction"],
}
SLOW_BECAUSE_FOLLOW = ["because {X} ahead is slowing", "as {X} in front brakes",
                       "to keep its distance from {X}", "behind {X}",
                       "since {X} ahead gets slower"]
STOP_LIGHT = ["at the red light", "for the traffic light", "at the signal"]
SOON = ["soon", "shortly", "right away", "immediately"]
LATER = ["later", "eventually", "toward the end", "a little later"]
GENERIC_AGENTS = ["an agent", "another car", "a vehicle", "the car ahead", "another vehicle"]


def _subject(scene, i: int, vtype: str, rng: random.Random) -> str:
    t = scene.agent_types[i]
    v = vtype.lower()
    if t == "pedestrian":
        return rng.choice(["The pedestrian", "The person", "The walker"])
    if t == "cyclist" or "bicycle" in v:
        return rng.choice(["The cyclist", "The bicycle", "The bike"])
    if t in ("truck",) or "truck" in v or "trailer" in v:
        return rng.choice(["The truck", "The lorry", "The agent"])
    if t == "bus" or "bus" in v or "coach" in v:
        return rng.choice(["The bus", "The agent"])
    if t == "motorcycle" or "moto" in v or "moped" in v:
        return rng.choice(["The motorbike", "The motorcycle", "The agent"])
    return rng.choice(["The agent", "The agent", "The car", "The vehicle", "This car",
                       "This vehicle"])


# ---------------------------------------------------------------------------- analysis
@dataclass
class Plan:
    """What the writer knows about one agent's future."""

    motion: str                       # slow, speedup, steady, fast, slowly, stopped, walk
    magnitude: str = "small"          # small | big (for slow / speedup)
    events: list[tuple[int, str, Any]] = field(default_factory=list)  # (step, kind, arg)
    follow: Any = None                # reference (agent number or None for generic)
    yield_to: list[tuple[int, Any]] = field(default_factory=list)
    junction: str = "default"
    stop_at_light: bool = False
    source: str = "geometry"


def _speeds(scene, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-step speed [T] (m/s) from consecutive valid positions, and its mask."""
    pos, val = scene.positions[i].astype(np.float64), scene.valid[i]
    sp = np.zeros(scene.n_steps)
    ok = np.zeros(scene.n_steps, bool)
    d = np.linalg.norm(np.diff(pos, axis=0), axis=-1) / scene.dt
    m = val[1:] & val[:-1]
    sp[1:][m] = d[m]
    ok[1:] = m
    return sp, ok


def _yaw_of(pos: np.ndarray, idx: Sequence[int]) -> float | None:
    if len(idx) < 2:
        return None
    d = pos[idx[-1]] - pos[idx[0]]
    if np.linalg.norm(d) < 1.0:
        return None
    return math.atan2(d[1], d[0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def motion_of(scene, i: int) -> dict[str, float] | None:
    """Speed and path figures of agent ``i`` from its trajectory, or None if its future has
    fewer than 10 valid steps."""
    t0 = scene.n_past - 1
    sp, ok = _speeds(scene, i)
    fut = np.arange(t0 + 1, scene.n_steps)
    fut_ok = fut[ok[fut]]
    if len(fut_ok) < 10 or not scene.valid[i, t0]:
        return None
    past = [t for t in range(max(1, t0 - 4), t0 + 1) if ok[t]]
    v0 = float(np.mean(sp[past])) if past else float(np.linalg.norm(scene.velocity[i, t0]))
    n_end = max(5, int(round(1.0 / scene.dt)))
    v_end = float(np.mean(sp[fut_ok[-n_end:]]))
    pos = scene.positions[i].astype(np.float64)
    valid_idx = np.flatnonzero(scene.valid[i])
    before = [t for t in valid_idx if t0 - 10 <= t <= t0]
    after = [t for t in valid_idx if t >= scene.n_steps - 11]
    y0 = _yaw_of(pos, before)
    if y0 is None:
        y0 = float(scene.heading[i, t0])
    y1 = _yaw_of(pos, after)
    dyaw = 0.0 if y1 is None else math.degrees(_wrap(y1 - y0))
    last = valid_idx[-1]
    rel = pos[last] - pos[t0]
    c, s = math.cos(y0), math.sin(y0)
    return {
        "v0": v0, "v_end": v_end, "v_mean": float(np.mean(sp[fut_ok])),
        "v_min": float(np.min(sp[fut_ok])), "dyaw": dyaw,
        "forward": float(c * rel[0] + s * rel[1]), "lateral": float(-s * rel[0] + c * rel[1]),
        "stopped_frac": float(np.mean(sp[fut_ok] < 0.3)),
        "first_stop": int(fut_ok[np.argmax(sp[fut_ok] < 0.3)]) if (sp[fut_ok] < 0.3).any()
        else -1,
    }


def _speed_motion(m: dict[str, float], pedestrian: bool) -> tuple[str, str]:
    v0, v1 = m["v0"], m["v_end"]
    dv = v1 - v0
    if m["stopped_frac"] > 0.9 and v0 < 0.5:
        return "stopped", "small"
    thr = max(1.5, 0.25 * max(v0, v1))
    if pedestrian:
        thr = max(0.5, 0.3 * max(v0, v1))
    mag = "big" if abs(dv) > (6.0 if not pedestrian else 1.0) else "small"
    if dv < -thr:
        return "slow", mag
    if dv > thr:
        return "speedup", mag
    if pedestrian:
        return "walk", "small"
    if m["v_mean"] > 11.0:
        return "fast", "small"
    if m["v_mean"] < 3.0:
        return "slowly", "small"
    return "steady", "small"


def plan_agent(scene, i: int, numbers: dict[int, int]) -> Plan | None:
    """The :class:`Plan` for agent ``i``; ``numbers`` maps scene index -> the "agent K" number
    for agents that may be referred to (the selected ones)."""
    m = motion_of(scene, i)
    if m is None:
        return None
    pedestrian = scene.agent_types[i] == "pedestrian"
    motion, mag = _speed_motion(m, pedestrian)
    plan = Plan(motion=motion, magnitude=mag)
    t0, last = scene.n_past - 1, scene.n_steps - 1
    sumo = scene.meta.get("sumo") if isinstance(scene.meta, dict) else None
    agents = sumo.get("agents") if isinstance(sumo, dict) else None
    if isinstance(agents, list) and i < len(agents) and isinstance(agents[i], dict):
        plan.source = "sumo"
        a = agents[i]
        net = sumo.get("net") or {}
        if "traffic_light" in str(net.get("junction_type", "")):
            plan.junction = "traffic_light"
        ids = list(scene.track_ids)

        def ref(vid: str) -> Any:
            k = ids.index(vid) if vid in ids else -1
            return numbers.get(k)  # None: a vehicle outside the selection

        junction_steps = []
        for j in a.get("junctions", []):
            enter, exit_, direction = int(j[0]), int(j[1]), str(j[2])
            if exit_ > t0 and enter <= t0 and direction in ("left", "right") \
                    and abs(_heading_change(scene, i, t0, min(exit_, last))) < TURN_MIN_DEG:
                continue  # the turn was all but done at t = 0: not a future turn
            if exit_ > t0:
                step = max(enter, t0 + 1)
                junction_steps.append(step)
                plan.events.append((step, direction if direction in
                                    ("left", "right", "uturn") else "straight", enter <= t0))
        for step, side in a.get("lane_changes", []):
            if int(step) > t0 and side in ("left", "right"):
                plan.events.append((int(step), "lc_" + side, None))
        for s0, s1 in a.get("stops", []):
            s0, s1 = int(s0), int(s1)
            if s1 <= t0:
                continue
            if s0 <= t0:
                if s1 >= last - 2:
                    plan.motion = "stopped"
                else:
                    plan.motion = "stopped"
                    plan.events.append((s1 + 1, "pull_away", None))
            else:
                plan.events.append((s0, "stop", None))
                if any(js >= s0 for js in junction_steps) and plan.junction == "traffic_light":
                    plan.stop_at_light = True
                if s1 < last - 5:
                    plan.events.append((s1 + 1, "pull_away", None))
        me = str(a.get("vehicle_id", scene.track_ids[i]))
        for step, other in a.get("yields", []):
            if int(step) >= t0 - 10 and str(other) != me:
                plan.yield_to.append((max(int(step), t0 + 1), ref(str(other))))
        leaders = [x for x in leader_per_step(a.get("leader"), scene.n_steps)[t0 + 1:]
                   if x and x != me]
        if leaders:
            vid, n = Counter(leaders).most_common(1)[0]
            if n >= 0.4 * (last - t0):
                plan.follow = ("ref", ref(vid))
    else:
        d = m["dyaw"]
        if abs(d) > 150:
            plan.events.append((t0 + 15, "uturn", False))
        elif abs(d) > 35 and m["forward"] > -1:
            plan.events.append((t0 + 10, "left" if d > 0 else "right", False))
        elif abs(d) < 15 and 2.0 < abs(m["lateral"]) < 6.0 and m["forward"] > 15:
            plan.events.append((t0 + 10, "lc_left" if m["lateral"] > 0 else "lc_right", None))
        if motion != "stopped" and m["first_stop"] > t0 and m["v0"] > 1.0:
            plan.events.append((m["first_stop"], "stop", None))
            if m["v_end"] > 1.0:
                plan.events.append((last - 5, "pull_away", None))
        elif motion != "stopped" and m["v0"] < 0.3 and m["v_end"] > 1.0:
            plan.events.append((t0 + 5, "pull_away", None))
        lead = _leader_by_geometry(scene, i, numbers)
        if lead is not None:
            plan.follow = ("ref", lead)
    if plan.motion == "stopped":
        plan.events = [e for e in plan.events if e[1] == "pull_away"]
        if plan.events:
            plan.motion = "stopped_then"
    plan.events.sort(key=lambda e: e[0])
    return plan


def leader_per_step(leader: Any, n_steps: int) -> list[str]:
    """The leader vehicle id at each step ("" for none), from either form the SUMO source
    writes: one id per step, or inclusive runs ``[[start, end, vehicle_id], ...]``."""
    out = [""] * n_steps
    if not leader:
        return out
    if all(isinstance(x, str) for x in leader):
        for t, x in enumerate(leader[:n_steps]):
            out[t] = x
        return out
    for run in leader:
        if isinstance(run, (list, tuple)) and len(run) == 3:
            a, b, vid = int(run[0]), int(run[1]), str(run[2] or "")
            for t in range(max(a, 0), min(b, n_steps - 1) + 1):
                out[t] = vid
    return out


def _leader_by_geometry(scene, i: int, numbers: dict[int, int]) -> int | None:
    """A selected agent 4..40 m ahead of ``i`` at t = 0, within 2 m laterally, on a heading
    within 30 deg, and moving (the nearest such one)."""
    t0 = scene.n_past - 1
    if scene.agent_types[i] == "pedestrian":
        return None
    p = scene.positions[:, t0].astype(np.float64)
    yaw = float(scene.heading[i, t0])
    c, s = math.cos(yaw), math.sin(yaw)
    best = None
    for k, num in numbers.items():
        if k == i or not scene.valid[k, t0] or scene.agent_types[k] == "pedestrian":
            continue
        rel = p[k] - p[i]
        fx, fy = c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]
        dy = abs(math.degrees(_wrap(float(scene.heading[k, t0]) - yaw)))
        if 4 <= fx <= 40 and abs(fy) < 2.0 and dy < 30:
            if best is None or fx < best[0]:
                best = (fx, num)
    return None if best is None else best[1]


# ---------------------------------------------------------------------------- rendering
def _agent_phrase(ref: Any, rng: random.Random) -> str:
    if isinstance(ref, int) and rng.random() < 0.85:
        return f"agent {ref}"
    return rng.choice(GENERIC_AGENTS)


def _pick(kind: str, rng: random.Random, **fmt: str) -> tuple[str, str]:
    third, ger = rng.choice(PHRASES[kind])
    return third.format(**fmt), ger.format(**fmt)


def render(plan: Plan, subject: str, rng: random.Random, t0: int) -> str:
    """One sentence from a :class:`Plan` (see the module docstring)."""
    jn = rng.choice(JUNCTIONS.get(plan.junction, JUNCTIONS["default"]))
    clauses: list[tuple[int, str, str]] = []   # (step, third, gerund)

    # speed / relation clause at the start
    follow_ref = plan.follow[1] if plan.follow else None
    follow_phrase = _agent_phrase(follow_ref, rng) if plan.follow else None
    m = plan.motion
    if m in ("slow", "speedup"):
        third, ger = _pick(m, rng)
        if rng.random() < 0.5:
            adv = rng.choice(SMALL if plan.magnitude == "small" else BIG)
            third, ger = f"{third} {adv}", f"{ger} {adv}"
        if m == "slow" and plan.yield_to and rng.random() < 0.6:
            step, r = plan.yield_to.pop(0)
            x = _agent_phrase(r, rng)
            why = rng.choice([f"to let {x} pass", f"because it has to give way to {x}",
                              f"to yield to {x}", f"as it waits for {x}"])
            third, ger = f"{third} {why}", f"{ger} {why}"
        elif m == "slow" and follow_phrase and rng.random() < 0.7:
            why = rng.choice(SLOW_BECAUSE_FOLLOW).format(X=follow_phrase)
            third, ger = f"{third} {why}", f"{ger} {why}"
            follow_phrase = None
        clauses.append((t0, third, ger))
    elif m in ("steady", "fast", "slowly", "walk"):
        clauses.append((t0, *_pick(m, rng)))
    elif m == "stopped":
        third, ger = _pick("stopped", rng)
        if plan.yield_to:
            step, r = plan.yield_to.pop(0)
            x = _agent_phrase(r, rng)
            third, ger = f"{third} for {x}", f"{ger} for {x}"
        elif follow_phrase:
            third, ger = f"{third} behind {follow_phrase}", f"{ger} behind {follow_phrase}"
            follow_phrase = None
        clauses.append((t0, third, ger))
    elif m == "stopped_then":
        third, ger = rng.choice([("is stopped at first", "being stopped"),
                                 ("waits at first", "waiting"),
                                 ("stands still for a moment", "standing still")])
        clauses.append((t0, third, ger))
    if follow_phrase:
        clauses.append((t0, *_pick("follow", rng, X=follow_phrase)))
    for step, r in plan.yield_to:
        clauses.append((step, *_pick("yield", rng, X=_agent_phrase(r, rng))))

    for step, kind, arg in plan.events:
        if kind in ("left", "right", "uturn"):
            third, ger = _pick(kind, rng)
            tail = rng.choice(TURN_TAILS).format(J=jn) if kind != "uturn" else ""
            if tail:
                third, ger = f"{third} {tail}", f"{ger} {tail}"
        elif kind == "straight":
            third, ger = _pick("straight", rng, J=jn)
        elif kind == "stop":
            third, ger = _pick("stop", rng)
            if plan.stop_at_light and rng.random() < 0.7:
                tail = rng.choice(STOP_LIGHT)
                third, ger = f"{third} {tail}", f"{ger} {tail}"
        else:
            third, ger = _pick(kind, rng)
        if rng.random() < 0.2:
            when = rng.choice(SOON if step - t0 < 10 else LATER)
            third = f"{third} {when}"
        clauses.append((step, third, ger))

    clauses.sort(key=lambda c: c[0])
    clauses = clauses[:4]
    if not any(k in ("left", "right", "uturn", "straight", "lc_left", "lc_right")
               for _, k, _ in plan.events) and plan.motion not in ("walk", "stopped") \
            and len(clauses) < 3 and rng.random() < 0.5:
        clauses.append((LANEKEEP_STEP, *_pick("lanekeep", rng)))
    return _join(subject, clauses, rng)


def _series(items: list[str], rng: random.Random) -> str:
    """Verb phrases in time order, joined with connectives."""
    if len(items) == 1:
        return items[0]
    if len(items) == 2:
        return rng.choice([f"{items[0]}, then {items[1]}", f"{items[0]} and then {items[1]}",
                           f"{items[0]} and {items[1]}"])
    head = ", ".join(items[:-1])
    return rng.choice([f"{head}, and finally {items[-1]}", f"{head} and then {items[-1]}",
                       f"{items[0]}, then {' and '.join(items[1:])}"])


def _join(subject: str, clauses: list[tuple[int, str, str]], rng: random.Random) -> str:
    low = subject[0].lower() + subject[1:]
    tail = ""
    if len(clauses) > 1 and clauses[-1][0] == LANEKEEP_STEP:
        tail = f" and {clauses[-1][1]}"
        clauses = clauses[:-1]
    th = [c[1] for c in clauses]
    ge = [c[2] for c in clauses]
    if len(th) == 2 and not tail:
        s = rng.choice([
            f"{subject} {_series(th, rng)}",
            f"{subject} {_series(th, rng)}",
            f"{subject} {th[0]} before {ge[1]}",
            f"After {ge[0]}, {low} {th[1]}",
            f"{subject} {th[1]} after {ge[0]}",
            f"{subject} {th[1]} while {ge[0]}",
        ])
    elif len(th) >= 3 and not tail and rng.random() < 0.3:
        s = f"While {ge[0]}, {low} {_series(th[1:], rng)}"
    else:
        s = f"{subject} {_series(th, rng)}{tail}"
    s = re.sub(r"\s+", " ", s).strip()
    return s + "."


# ---------------------------------------------------------------------------- driver
def _rng(seed: int, scenario_id: str, track_id: str, k: int) -> random.Random:
    h = hashlib.sha256(f"{seed}\0{scenario_id}\0{track_id}\0{k}".encode("utf-8")).digest()
    return random.Random(int.from_bytes(h[:8], "big"))


def caption_scene(scene, *, seed: int = 0, per_agent: int = 1, max_agents: int = 4,
                  ) -> tuple[list[dict[str, Any]], Counter]:
    """Caption rows for the selected agents of one scene, and a Counter of skipped agents
    by reason."""
    from ..data import select_agents

    sel = select_agents(scene, max_agents)
    numbers = {k: k + 1 for k in sel}
    sumo = scene.meta.get("sumo") if isinstance(scene.meta, dict) else None
    vtypes = [a.get("vtype", "") for a in sumo.get("agents", [])] \
        if isinstance(sumo, dict) and isinstance(sumo.get("agents"), list) else []
    rows, skipped = [], Counter()
    end = round(scene.n_future * scene.dt, 6)
    for i in sel:
        plan = plan_agent(scene, i, numbers)
        if plan is None:
            skipped["fewer than 10 valid future steps"] += 1
            continue
        seen: set[str] = set()
        for k in range(per_agent * 4):
            if len(seen) >= per_agent:
                break
            rng = _rng(seed, scene.scenario_id, scene.track_ids[i], k)
            p = Plan(**{**plan.__dict__, "events": list(plan.events),
                        "yield_to": list(plan.yield_to)})
            text = render(p, _subject(scene, i, vtypes[i] if i < len(vtypes) else "", rng),
                          rng, scene.n_past - 1)
            if text in seen:
                continue
            seen.add(text)
            rows.append({"scenario_id": scene.scenario_id, "track_id": scene.track_ids[i],
                         "caption": text, "annotator": WRITER, "start_time": 0.0,
                         "end_time": end, "_source": plan.source})
    return rows, skipped


def write_captions_csv(scenes: Iterable, out: str | os.PathLike, *, seed: int = 0,
                       per_agent: int = 1, max_agents: int = 4,
                       overwrite: bool = False) -> dict[str, Any]:
    """Write machine-made captions of ``scenes`` to the CSV ``out`` (atomically)."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists (pass --overwrite to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    n_scenes = n_caps = 0
    skipped: Counter = Counter()
    words: Counter = Counter()
    sources: Counter = Counter()
    try:
        with open(tmp, "w", encoding="utf-8", newline="") as f:
            w = csv.writer(f)
            w.writerow(CSV_COLUMNS)
            for scene in scenes:
                n_scenes += 1
                rows, sk = caption_scene(scene, seed=seed, per_agent=per_agent,
                                         max_agents=max_agents)
                skipped.update(sk)
                for r in rows:
                    w.writerow([r[c] for c in CSV_COLUMNS])
                    words.update(re.findall(r"[a-z]+", r["caption"].lower()))
                    sources[r["_source"]] += 1
                    n_caps += 1
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return {"scenes": n_scenes, "captions": n_caps, "distinct_words": len(words),
            "from_sumo_meta": sources["sumo"], "from_geometry": sources["geometry"],
            "skipped_agents": dict(skipped), "seed": seed, "out": str(out)}
