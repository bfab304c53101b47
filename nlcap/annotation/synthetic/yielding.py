"""The Yield filter."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .config import TOK, window_steps
from .ops import _point_seg, _unique
from .paths import _crossings, _extensions, _near_path, _seg_blocks

if TYPE_CHECKING:  # names used in annotations only
    from .chunk import _Chunk
    from .config import SyntheticConfig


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
