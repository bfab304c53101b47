"""Agent pairs of a chunk and the Follow filter."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .config import TOK, window_steps
from .ops import _cross_groups, _runs, _unique, _wrap_deg
from .paths import _near_path, _seg_blocks

if TYPE_CHECKING:  # names used in annotations only
    from .chunk import _Chunk
    from .config import SyntheticConfig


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


