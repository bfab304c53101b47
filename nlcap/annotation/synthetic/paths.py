"""Paths for Yield: lanes under an agent, their chains along the lane graph, path extensions,
and the block-culled geometric tests between paths."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .lanes import _expand
from .ops import _cross_groups, _point_seg

if TYPE_CHECKING:  # names used in annotations only
    from .chunk import _Chunk
    from .config import SyntheticConfig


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


