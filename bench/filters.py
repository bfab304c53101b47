"""The synthetic-language filters measured against SUMO's own record of each maneuver.

    python bench/filters.py [--quick] [--json] [--scenes N] [--seed S] [--data DIR]
                            [--config JSON]

Simulates windows with :mod:`nlcap.sources.sumo` (or reads a simulated dataset with
``--data``), runs the filters of :mod:`nlcap.annotation.synthetic` and compares, per agent
that the labeller describes, the tokens of the *future* segments (every filter's output,
before the description chain picks a few) with ``scene.meta["sumo"]``. Agents it does not
describe (the paper's rule: static, too short, not valid at t = 0) are left out of
``precision`` / ``recall`` / ``support``; ``recall_every_agent`` counts their truth as
misses too (a queue of vehicles standing at a light holds most of SUMO's stops), and
``dont_care_predicted`` counts the predictions scored neither way:

==================  ==========================================================================
token               SUMO truth (future = window steps t0+1 .. T-1, t0 = n_past - 1)
==================  ==========================================================================
TurnLeft/Right      a junction passage with that direction overlaps the future and SUMO's own
                    heading turns by >= ``TURN_MIN_DEG`` that way within the overlap; don't
                    care: such a passage turning less (the turn lies mostly outside the
                    window), a U-turn, or a "straight" passage whose heading turns by more
LaneChangeL/R       a lane change to that side at a future step; don't care within
                    ``LC_MARGIN`` steps of either end of the future (the centreline switch
                    lags SUMO's lane index by 1-6 steps, median 2, so it may fall outside);
                    opposite changes within ``FLICKER`` steps (SUMO's sublane model flipping
                    the index while a vehicle straddles a boundary) are don't care
Stop                a stop run (SUMO speed < 0.1 m/s) overlapping the future; don't care:
                    SUMO's speed dips below the labeller's Stop bound (``slow_speed``, or
                    ``slow_speed + stop_hysteresis`` while stopped) in the future without a
                    stop (crawling between the two definitions)
Follow Agent#k      SUMO's leader is agent k for >= ``FOLLOW_MIN`` future steps (pair-level:
                    the referred agent must match); don't care: 1 .. FOLLOW_MIN-1 steps, or
                    a "leader" whose heading differs by more than ``CROSSING_DEG`` at every
                    one of those steps (SUMO reports vehicles on foe lanes of a junction ahead:
                    crossing traffic, waited for rather than followed)
Yield Agent#k       a SUMO yield record to agent k entering the junction in the future; don't
                    care: records up to ``YIELD_PAST`` steps before t0 (still yielding at t0);
                    a target already inside a junction when the window starts (sumo.py
                    keeps only yields whose junction entry lies inside the window); records
                    whose two connections (matched to the agents' centre positions inside the
                    junction) stay more than ``LANES_MEET`` m apart (SUMO's right of way is
                    per pair of roads: a turn gives way to every connection into the same
                    road, whichever lane, so turns into parallel lanes 3.2 m apart are a
                    SUMO yield whose paths never meet, while the issue's Yield needs paths
                    that intersect; measured, matched pairs are either <= 0.3 m or >= 1.7 m
                    apart); and two cases sumo.py cannot record, since it records at the
                    target's junction entry and only foes that entered before it (besides
                    waits at an internal waiting point, which it records): agent k
                    entering a junction, at the target's entry step or later, while the
                    target is inside it, and agent k passing a junction that the
                    target's last lane leads into (the target has not entered it by the
                    window's end: its entry, and any record, come after the window)
MoveFast/Slow,      reference is SUMO's own speed (scene.velocity) through the same rules
SpeedUp/SlowDown    (classes with hysteresis, unsmoothed; the two-window acceleration test): a
                    consistency check of the position-based speed, not an independent truth
LaneKeep            no lane change in the future (while on a mapped lane)
==================  ==========================================================================

Precision = TP / predicted, recall = TP / support (true cases); don't-care cases count in
neither. The description-level table (``descriptions``) scores the chained descriptions
the model trains on: its recall is bounded by the chain choosing few tokens, so only its
precision is comparable with the filters'.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict

import numpy as np


from nlcap.annotation import synthetic as syn  # noqa: E402

TURN_MIN_DEG = 30.0
LC_MARGIN = 6
FLICKER = 10
FOLLOW_MIN = 10
CROSSING_DEG = 60.0
YIELD_PAST = 15
LANES_MEET = 1.0  # m: connections closer than this meet (crossing, or merging into one lane)
CONN_FIT = 1.0  # m: mean distance of a passage's positions to the connection it is matched to
CONN_MIN_STEPS = 3
CONN_TIE = 0.3  # m: connections fitting within this of the best are all candidates
GOALS = {"TurnLeft": 0.95, "TurnRight": 0.95, "LaneChangeLeft": 0.95, "LaneChangeRight": 0.95,
         "Stop": 0.95, "Follow": 0.85, "Yield": 0.85}
EVAL_TOKENS = ("MoveFast", "MoveSlow", "Stop", "SpeedUp", "SlowDown", "TurnLeft", "TurnRight",
               "LaneKeep", "LaneChangeLeft", "LaneChangeRight", "Follow", "Yield")


def leader_per_step(rec, T: int) -> list[str]:
    """SUMO's leader per window step: accepts runs ``[[start, end, id], ...]`` or a per-step
    list of ids."""
    lead = rec.get("leader", [])
    if len(lead) == T and all(isinstance(x, str) for x in lead):
        return list(lead)
    out = [""] * T
    for item in lead:
        a, b, vid = item
        for t in range(max(0, int(a)), min(T - 1, int(b)) + 1):
            out[t] = str(vid)
    return out


def _speed_ref(scene, cfg: syn.SyntheticConfig):
    """Kinematic reference tokens from SUMO's own speed (scene.velocity): set per agent."""
    sp = np.linalg.norm(scene.velocity, axis=-1).astype(np.float64)
    ok = scene.valid
    t0, dt = scene.n_past - 1, scene.dt
    classes = syn.ops._speed_classes(sp.astype(np.float32), ok, cfg)
    acc = np.zeros_like(sp)
    acc[:, :-1] = np.diff(sp, axis=1) / dt
    acc[:, -1] = acc[:, -2]
    aok = ok.copy()
    aok[:, :-1] &= ok[:, 1:]
    edge = syn.window_steps(cfg.edge_window, dt) if cfg.edge_window > 0 else None
    acc_lab = syn.ops._window_label(acc, aok, syn.window_steps(cfg.accel_window, dt), cfg.accel,
                                    cfg.accel_std, syn.TOK["SpeedUp"], syn.TOK["SlowDown"], edge)
    out = []
    for a in range(scene.n_agents):
        toks = {syn.SEGMENT_TOKENS[c] for c in classes[a, t0 + 1:].tolist() if c}
        toks.discard("Stop")  # Stop is scored against SUMO's stop record instead
        toks |= {syn.SEGMENT_TOKENS[c] for c in acc_lab[a, t0 + 1:].tolist() if c}
        out.append(toks)
    return out


def truth(scene, cfg: syn.SyntheticConfig):
    """Per agent: (true set, don't-care set) of tokens; Follow/Yield as (token, other index)."""
    meta = scene.meta.get("sumo")
    if meta is None:
        raise ValueError(f"scene {scene.scenario_id!r}: no meta['sumo'] (not a SUMO scene)")
    T, t0 = scene.n_steps, scene.n_past - 1
    vid_index = {v: k for k, v in enumerate(scene.track_ids)}
    ref = _speed_ref(scene, cfg)
    junc: dict = {k: r.get("junctions", []) for k, r in enumerate(meta["agents"])}
    junc["conns"] = _connections(scene) if any(r.get("yields") for r in meta["agents"]) else {}
    out = []
    for a, rec in enumerate(meta["agents"]):
        ahead = _junctions_ahead(scene, a) if any(junc[k] for k in range(len(meta["agents"]))
                                                   if k != a) else set()
        pos, dc = set(ref[a]), set()
        yaw = np.degrees(np.unwrap(scene.heading[a].astype(np.float64)))
        for enter, exit_, d, *_ in rec.get("junctions", []):
            lo, hi = max(enter, t0), min(exit_ + 1, T - 1)
            if hi <= lo and not (t0 - 5 <= exit_ <= t0):
                continue
            turn = yaw[hi] - yaw[lo] if hi > lo else 0.0
            tok = {"left": "TurnLeft", "right": "TurnRight"}.get(d)
            if d == "uturn":
                dc |= {"TurnLeft", "TurnRight"}
            elif tok == "TurnLeft" and turn >= TURN_MIN_DEG or \
                    tok == "TurnRight" and turn <= -TURN_MIN_DEG:
                pos.add(tok)
            elif tok:
                dc.add(tok)
            elif abs(turn) >= TURN_MIN_DEG:  # "straight" that bends
                dc.add("TurnLeft" if turn > 0 else "TurnRight")
        any_lc = False
        lcs = rec.get("lane_changes", [])
        # SUMO's sublane model flips the lane index back and forth while a vehicle straddles
        # a boundary: opposite changes within FLICKER steps are not maneuvers (don't care)
        flick = {k for k in range(len(lcs)) for m in range(len(lcs))
                 if m != k and lcs[m][1] != lcs[k][1] and abs(lcs[m][0] - lcs[k][0]) <= FLICKER}
        for k, (s, d) in enumerate(lcs):
            if k in flick:
                dc.add("LaneChangeLeft" if d == "left" else "LaneChangeRight")
                any_lc = True
                continue
            tok = "LaneChangeLeft" if d == "left" else "LaneChangeRight"
            if t0 + LC_MARGIN < s <= T - 1 - LC_MARGIN:
                pos.add(tok)
                any_lc = True
            elif t0 - LC_MARGIN <= s <= T - 1:
                dc.add(tok)
                any_lc = True
        if not any_lc:
            pos.add("LaneKeep")
        else:
            dc.add("LaneKeep")
        for s, e in rec.get("stops", []):
            if e > t0:
                pos.add("Stop")
            elif e >= t0 - 1:
                dc.add("Stop")
        if "Stop" not in pos and (np.linalg.norm(scene.velocity[a, t0:], axis=-1)
                                  < cfg.slow_speed + cfg.stop_hysteresis).any():
            dc.add("Stop")
        lead = leader_per_step(rec, T)[t0 + 1:]
        for vid, k in vid_index.items():
            if k == a:
                continue
            steps = [t0 + 1 + q for q, x in enumerate(lead) if x == vid]
            n = len(steps)
            # SUMO's leader search also returns vehicles on foe lanes of a junction ahead:
            # crossing traffic (heading off by more than CROSSING_DEG throughout) is waited
            # for, not followed
            crossing = n > 0 and bool((np.degrees(np.abs(
                (scene.heading[k, steps] - scene.heading[a, steps] + np.pi) % (2 * np.pi)
                - np.pi)) > CROSSING_DEG).all())
            if n >= FOLLOW_MIN and not crossing:
                pos.add(("Follow", k))
            elif n > 0:
                dc.add(("Follow", k))
        # sumo.py records a yield at the junction entry, and only entries inside the window:
        # a target already in a junction at the window's start may yield there unrecorded
        for enter, exit_, *_ in rec.get("junctions", []):
            if enter <= 0 and exit_ > t0:
                for k in range(scene.n_agents):
                    if k != a:
                        dc.add(("Yield", k))
        for k in _unrecorded_yields(scene, junc, a, ahead):
            dc.add(("Yield", k))
        for s, vid in rec.get("yields", []):
            k = vid_index.get(vid)
            if k is None:
                continue
            if t0 < s <= T - 1:
                if _lanes_apart(scene, junc, a, k, s):
                    dc.add(("Yield", k))
                else:
                    pos.add(("Yield", k))
            elif t0 - YIELD_PAST <= s <= t0:
                dc.add(("Yield", k))
        out.append((pos, dc))
    return out


# ----------------------------------------------------------------------------- yield truth
def _densify(poly: np.ndarray, step: float = 0.5) -> np.ndarray:
    seg = np.sqrt(((poly[1:] - poly[:-1]) ** 2).sum(-1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, cum[-1], max(2, int(np.ceil(cum[-1] / step)) + 1))
    return np.stack([np.interp(q, cum, poly[:, 0]), np.interp(q, cum, poly[:, 1])], -1)


def _junction_id(lane_id: str) -> str:
    """``:J_3_0`` (a SUMO internal lane) -> ``J``."""
    return lane_id[1:].rsplit("_", 2)[0]


def _connections(scene) -> dict[str, list[np.ndarray]]:
    """Per junction: the path of each connection through it (the internal lane leaving an
    incoming lane, then the internal lanes it continues on), densified to 0.5 m."""
    byid = {ln.id: ln for ln in scene.lanes}
    out: dict[str, list[np.ndarray]] = {}
    for ln in scene.lanes:
        if not ln.is_intersection or any(byid[p].is_intersection for p in ln.predecessors
                                         if p in byid):
            continue
        parts, cur = [ln.centerline], ln
        for _ in range(3):
            nxt = [byid[x] for x in cur.successors if x in byid and byid[x].is_intersection]
            if len(nxt) != 1:
                break
            cur = nxt[0]
            parts.append(cur.centerline)
        out.setdefault(_junction_id(ln.id), []).append(
            _densify(np.concatenate(parts).astype(np.float64)))
    return out


def _passage_paths(scene, conns, a: int, enter: int, exit_: int, jid: str) -> list[np.ndarray]:
    """The connections agent ``a`` may have driven through junction ``jid``.

    SUMO's steps enter..exit are those of the vehicle's front; positions are its centre,
    half a length behind (6 m for a bus), so the centre's junction steps are found by the
    distance travelled. Candidates: connections the centre's positions fit within
    ``CONN_FIT`` m on average, and within ``CONN_TIE`` m of the best fit (several where
    the observed part does not tell them apart). Empty: not identifiable in the window
    (fewer than ``CONN_MIN_STEPS`` observed centre positions inside)."""
    from nlcap.sources.sumo import VTYPES

    T = scene.n_steps
    v = np.nonzero(scene.valid[a])[0]
    if len(v) < 2 or not conns.get(jid):
        return []
    p = scene.positions[a, v].astype(np.float64)
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(((p[1:] - p[:-1]) ** 2).sum(-1)))])
    vt = scene.meta["sumo"]["agents"][a].get("vtype", "car")
    half = 0.5 * (VTYPES[vt][2] if vt in VTYPES else 4.5)
    lo = np.interp(enter, v, cum) + half
    hi = np.interp(exit_, v, cum) + half if exit_ < T - 1 else np.inf
    inside = (cum >= lo) & (cum <= hi)
    if inside.sum() < CONN_MIN_STEPS:
        return []
    q = p[inside]
    fit = np.array([np.sqrt(((q[:, None] - c[None]) ** 2).sum(-1)).min(1).mean()
                    for c in conns[jid]])
    best = float(fit.min())
    if best > CONN_FIT:
        return []
    return [conns[jid][k] for k in np.nonzero(fit <= best + CONN_TIE)[0]]


def _lanes_apart(scene, junc, a: int, k: int, s: int) -> bool:
    """Do the connections of a SUMO yield record (``a`` entered a junction at step ``s``
    giving way to ``k``) stay more than ``LANES_MEET`` m apart? SUMO's right of way is
    decided per pair of roads, so a connection gives way to every connection into the
    same road whichever lane it takes: two turns into parallel lanes 3.2 m apart are a
    yield in SUMO's record but their paths never meet (the issue's Yield needs paths that
    intersect). False unless every connection either agent may have taken is identified
    and apart from every one the other may have taken."""
    ja = [x for x in junc[a] if x[0] == s]
    if not ja:
        return False
    jid = ja[0][3]
    jk = [x for x in junc[k] if x[3] == jid]
    if not jk:
        return False
    conns = junc["conns"]
    pa = _passage_paths(scene, conns, a, ja[0][0], ja[0][1], jid)
    pk = _passage_paths(scene, conns, k, jk[0][0], jk[0][1], jid)
    if not pa or not pk:
        return False
    d = min(float(np.sqrt(((x[:, None] - y[None]) ** 2).sum(-1)).min()) for x in pa for y in pk)
    return d > LANES_MEET


def _unrecorded_yields(scene, junc, a: int, ahead: set[str]) -> list[int]:
    """Other agents ``a`` may give way to where sumo.py keeps no record (don't care).

    sumo.py records a yield when the target *enters* a junction, to foes that entered
    before it, and only entries inside the window (and a wait at a left turn's internal
    waiting point, to the foes passing it); so it misses (1) a target inside a junction
    giving way elsewhere than at an internal waiting point to a foe that enters after the
    target did or at the same step, and (2) a target that ends the window on a lane leading into a
    junction (``ahead``: waiting at the stop line) which another agent crosses in the
    window: its entry, and the record, come after the window.
    """
    t0 = scene.n_past - 1
    out = []
    for k in range(scene.n_agents):
        if k == a:
            continue
        for ek, xk, _d, jk, *_ in junc[k]:
            if xk <= t0 - YIELD_PAST:
                continue
            # a foe entering at the target's own entry step counts too: sumo.py keeps only
            # foes that entered strictly before the target (s_o < s_t)
            inside = any(ja == jk and ea <= ek <= xa and xa > t0
                         for ea, xa, _da, ja, *_ in junc[a])
            entered = any(ja == jk for _e, _x, _da, ja, *_ in junc[a])
            if inside or (jk in ahead and not entered):
                out.append(k)
                break
    return out


def _junctions_ahead(scene, a: int) -> set[str]:
    """Junctions the normal lane under agent ``a``'s last position leads into (the lane
    within 2 m running within 45 deg of its heading, nearest first)."""
    v = np.nonzero(scene.valid[a])[0]
    if len(v) == 0:
        return set()
    p = scene.positions[a, v[-1]].astype(np.float64)
    h = float(scene.heading[a, v[-1]])
    u = np.array([np.cos(h), np.sin(h)])
    best, bd = None, 2.0
    for ln in scene.lanes:
        if ln.is_intersection:
            continue
        c = ln.centerline.astype(np.float64)
        e = c[1:] - c[:-1]
        den = np.maximum((e * e).sum(-1), 1e-12)
        t = np.clip(((p - c[:-1]) * e).sum(-1) / den, 0, 1)
        d = np.sqrt((((c[:-1] + t[:, None] * e) - p) ** 2).sum(-1))
        q = int(np.argmin(d))
        if d[q] <= bd and (e[q] @ u) >= np.cos(np.radians(45.0)) * np.sqrt(den[q]):
            best, bd = ln, float(d[q])
    if best is None:
        return set()
    return {_junction_id(x) for x in best.successors if x.startswith(":")}


def _key(x):
    return x[0] if isinstance(x, tuple) else x


def score(scenes, ann: syn.Annotation, cfg: syn.SyntheticConfig):
    tp = defaultdict(int)
    fp = defaultdict(int)
    fn = defaultdict(int)
    dtp = defaultdict(int)
    dfp = defaultdict(int)
    dc_pred = defaultdict(int)  # predictions that are neither true nor false: don't care
    fn_skip = defaultdict(int)  # SUMO's truth on agents the labeller does not describe
    examples = defaultdict(list)
    n_eval = n_skip = n_nomap = 0
    for si, sc in enumerate(scenes):
        tr = truth(sc, cfg)
        for a in range(sc.n_agents):
            if ann.reasons[si][a] not in (0, syn.REASONS.index("no_tokens")):
                n_skip += 1
                for p in tr[a][0]:  # an agent it skips (static, too short) misses these
                    if ann.has_map[si] or _key(p) not in syn.LANE_TOKENS:
                        fn_skip[_key(p)] += 1
                continue
            n_eval += 1
            pos, dc = tr[a]
            pred = set()
            for tok, s, e, r in ann.segments[si][a]:
                pred.add((tok, r) if r >= 0 else tok)
            if not ann.has_map[si]:
                n_nomap += 1
                pos = {p for p in pos if _key(p) not in syn.LANE_TOKENS}
                pred = {p for p in pred if _key(p) not in syn.LANE_TOKENS}
            for p in pred:
                if p in pos:
                    tp[_key(p)] += 1
                elif p not in dc:
                    fp[_key(p)] += 1
                    examples[("fp", _key(p))].append((sc.scenario_id, a))
                else:
                    dc_pred[_key(p)] += 1
            for p in pos:
                if p not in pred:
                    fn[_key(p)] += 1
                    examples[("fn", _key(p))].append((sc.scenario_id, a))
            # description level: tokens the chain kept
            toks = ann.descriptions[si][a]
            k = 0
            sel = None
            while k < len(toks):
                t = toks[k]
                if t in ("Follow", "Yield") and k + 1 < len(toks) \
                        and toks[k + 1].startswith("Agent#"):
                    if sel is None:
                        from nlcap.data import select_agents
                        sel = select_agents(sc, cfg.max_agents)
                    p = (t, sel[int(toks[k + 1][6:]) - 1])
                    k += 2
                else:
                    p = t
                    k += 1
                if p in pos:
                    dtp[_key(p)] += 1
                elif p not in dc:
                    dfp[_key(p)] += 1
    table = {}
    for t in EVAL_TOKENS:
        sup = tp[t] + fn[t]
        npred = tp[t] + fp[t]
        all_sup = sup + fn_skip[t]
        table[t] = {"precision": round(tp[t] / npred, 4) if npred else None,
                    "recall": round(tp[t] / sup, 4) if sup else None,
                    "support": sup, "predicted": npred, "dont_care_predicted": dc_pred[t],
                    "recall_every_agent": round(tp[t] / all_sup, 4) if all_sup else None,
                    "support_every_agent": all_sup}
    desc = {}
    for t in EVAL_TOKENS:
        n = dtp[t] + dfp[t]
        desc[t] = {"precision": round(dtp[t] / n, 4) if n else None, "predicted": n}
    return table, desc, {"agents_evaluated": n_eval, "agents_not_described": n_skip,
                         "agents_without_map": n_nomap}, examples


def load_or_simulate(args):
    if args.data:
        from nlcap.data import load_scenes

        ds = load_scenes(args.data)
        return list(ds.scenes(range(min(args.scenes or len(ds), len(ds)))))
    from nlcap.sources.sumo import SimConfig, simulate

    n = args.scenes or (600 if args.quick else 3000)
    return list(simulate(SimConfig(scenes=n, seed=args.seed, workers=2)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="600 scenes (under 2 minutes)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--scenes", type=int, default=0,
                    help="scenes to simulate (default 3000), or with --data the first N read")
    ap.add_argument("--seed", type=int, default=7, help="simulation seed (default 7)")
    ap.add_argument("--data", default="", help="read a simulated dataset instead")
    ap.add_argument("--examples", type=int, default=0, help="print N failing cases per token")
    ap.add_argument("--config", default="{}",
                    help="labeller settings to change, as JSON (e.g. '{\"yield_other_moving\": 0}');"
                    " the speed words' reference and the agent selection read them too")
    a = ap.parse_args(argv)
    t = time.perf_counter()
    scenes = load_or_simulate(a)
    t_sim = time.perf_counter() - t
    cfg = syn.SyntheticConfig.from_dict(json.loads(a.config))
    t = time.perf_counter()
    ann = syn.annotate(scenes, cfg, seed=0, return_segments=True)
    t_lab = time.perf_counter() - t
    table, desc, counts, examples = score(scenes, ann, cfg)
    info = {"scenes": len(scenes), **counts, "simulate_s": round(t_sim, 1),
            "label_s": round(t_lab, 2)}
    if a.json:
        print(json.dumps({**table, "descriptions": desc, "info": info}, indent=1))
    else:
        print(f"{'token':16s} {'precision':>9s} {'recall':>7s} {'support':>8s} {'predicted':>9s}"
              f" {'goal':>5s}  desc.prec  dont_care  recall_every_agent (support)")
        fmt = lambda v: "   -" if v is None else f"{v:.3f}"  # noqa: E731
        for tk, r in table.items():
            g = GOALS.get(tk)
            print(f"{tk:16s} {fmt(r['precision']):>9s} {fmt(r['recall']):>7s} {r['support']:8d} "
                  f"{r['predicted']:9d} {'' if g is None else f'{g:.2f}':>5s}  "
                  f"{fmt(desc[tk]['precision']):>9s}  {r['dont_care_predicted']:9d}  "
                  f"{fmt(r['recall_every_agent'])} ({r['support_every_agent']})")
        print(json.dumps(info))
    if a.examples:
        for (kind, tk), ex in sorted(examples.items()):
            print(kind, tk, ex[: a.examples], file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
