"""The lane filters (LaneKeep / LaneChangeLeft / LaneChangeRight): nearest lanes per step, the
lane graph resolved on demand, and the lane relations they are judged by."""

from __future__ import annotations

import itertools
import operator
from typing import Any, TYPE_CHECKING

import numpy as np

from .config import TOK, window_steps
from .ops import (
    _candidate_segments, _ffill_skips, _group_min_dist, _point_seg, _scene_links, _seg_min,
    _unique,
)

if TYPE_CHECKING:  # names used in annotations only
    from .chunk import _Chunk
    from .config import SyntheticConfig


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


