"""One chunk of scenes as flat per-agent arrays, the per-chunk pipeline (every filter, then
the chain) and the chain itself."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ...scene import Scene
from ...vocab.base import AGENT_TOKENS
from .config import FAMILIES, OPPOSITES, REASONS, SEGMENT_TOKENS, TOK, _FAMILY_OF, window_steps
from .follow import _follow, _pairs
from .lanes import _lanes
from .ops import _mix64, _runs, _scene_key, _smooth, _speed_classes, _window_label, _wrap_deg
from .yielding import _yield

if TYPE_CHECKING:  # names used in annotations only
    from .config import SyntheticConfig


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


