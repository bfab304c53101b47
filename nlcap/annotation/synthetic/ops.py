"""Vectorised array helpers and geometry shared by the filters: windowed means, runs, group
reductions, point-segment distances, the random tie-break hash."""

from __future__ import annotations

import hashlib
import itertools
import operator
from typing import TYPE_CHECKING

import numpy as np

from ...scene import Scene
from .config import TOK

if TYPE_CHECKING:  # names used in annotations only
    from .config import SyntheticConfig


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


