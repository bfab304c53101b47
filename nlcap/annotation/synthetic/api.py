"""The public API: :func:`describe`, :func:`annotate`, :func:`annotate_dataset` (forked workers
included), the results type and the dataset statistics."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from ...data import gc_paused
from ...scene import Scene
from ...vocab.base import AGENT_TOKENS, SYNTHETIC_WORDS
from .chunk import _annotate_chunk
from .config import REASONS, SyntheticConfig


@dataclass
class Annotation:
    """What :func:`annotate` returns.

    ``descriptions[s][a]``: content tokens of agent ``a`` of scene ``s`` (all scene agents).
    ``reasons[s][a]``: index into :data:`REASONS`. ``has_map[s]``: the scene has lanes (and
    ``use_lanes``). ``segments[s][a]`` (when asked): the future segments of every filter,
    before the chain, as ``(token, start, end, ref)`` with ``ref`` the other agent's scene
    index (-1 for none) and steps in the window (t = 0 is ``n_past - 1``); references to
    agents outside the selection are kept here.
    """

    descriptions: list[list[list[str]]]
    reasons: list[list[int]]
    has_map: list[bool]
    segments: list[list[list[tuple[str, int, int, int]]]] | None = None

    def stats(self) -> dict[str, Any]:
        return description_stats(self.descriptions, self.has_map, self.reasons)


def description_stats(descriptions: Sequence[Sequence[Sequence[str]]],
                      has_map: Sequence[bool] | None = None,
                      reasons: Sequence[Sequence[int]] | None = None) -> dict[str, Any]:
    """The paper's dataset table over per-scene, per-agent token lists.

    ``trajectories``: agents; ``with_description``: agents with at least one token;
    ``referring_to_agents``: descriptions with an ``Agent#k``; ``avg_tokens``: content tokens
    per description (over agents with one); ``vocab_size``: the 16 words (specials excluded);
    ``token_counts``: occurrences of each word.
    """
    counts = {w: 0 for w in SYNTHETIC_WORDS}
    n = with_d = refer = tokens = 0
    unknown: dict[str, int] = {}
    for scene in descriptions:
        for toks in scene:
            n += 1
            if not toks:
                continue
            with_d += 1
            tokens += len(toks)
            ref = False
            for t in toks:
                if t in counts:
                    counts[t] += 1
                else:
                    unknown[t] = unknown.get(t, 0) + 1
                ref |= t in AGENT_TOKENS
            refer += ref
    out: dict[str, Any] = {
        "scenes": len(descriptions),
        "trajectories": n,
        "with_description": with_d,
        "referring_to_agents": refer,
        "avg_tokens": round(tokens / with_d, 4) if with_d else 0.0,
        "vocab_size": len(SYNTHETIC_WORDS),
        "token_counts": counts,
    }
    if unknown:
        out["unknown_tokens"] = unknown
    if has_map is not None:
        out["scenes_without_map"] = int(sum(not m for m in has_map))
        out["trajectories_without_map"] = int(sum(len(d) for d, m in zip(descriptions, has_map)
                                                  if not m))
        out["lane_tokens"] = ("produced" if any(has_map) else
                              "not produced: no scene has a map")
    if reasons is not None:
        rc = {r: 0 for r in REASONS}
        for scene in reasons:
            for r in scene:
                rc[REASONS[r]] += 1
        out["reasons"] = rc
    return out


# ============================================================================ public API
def describe(scenes: Sequence[Scene] | Iterable[Scene], config: SyntheticConfig | None = None,
             seed: int = 0, workers: int = 1) -> list[list[list[str]]]:
    """Per scene, per scene agent (all of them), the description's content tokens."""
    return annotate(scenes, config, seed, workers=workers).descriptions


_FORK_STATE: tuple | None = None  # what forked workers read (set only around a pool)


#: most scenes per chunk inside a forked worker. 128 had been chosen for fewer first-touch
#: page faults (11k instead of 15.6k per 512-scene part); the smaller chunks cost more (about
#: 8% per scene: per-chunk overheads) than those faults save: with the default 512 the
#: workers and this process take about as long for equal shares (3-7% more trajectories per
#: CPU second of both processes on the bench's scenes)
_FORK_SUBCHUNK = 512


#: fewest trajectories a share must hold for ``workers`` to fork. A pool costs tens of ms,
#: more as this process grows; ``python bench/share_size.py`` (two runs, bench/README.md)
#: found 2 workers slower than one process up to 414 trajectories in all, on SUMO and real
#: scenes alike, and 0.75-1.28x from 664 to 1,923. The old rule, at least 64 scenes a
#: share, forked from 65 scenes (about 160 SUMO trajectories)
_SHARE_AGENTS = 512


def _split_by_agents(idx: list[int], n_agents: list[int], w: int) -> list[list[int]]:
    """Consecutive parts of ``idx``: as many as ``w``, fewer where a part would hold under
    ``_SHARE_AGENTS`` agents, each cut where the running count of agents comes nearest to
    an equal share; a part left under ``_SHARE_AGENTS`` (by lumpy scenes) joins its
    smaller neighbour."""
    c = np.cumsum(np.asarray(n_agents, np.int64))
    total = int(c[-1]) if len(c) else 0
    k = max(1, min(w, total // _SHARE_AGENTS))
    cuts = [int(np.argmin(np.abs(c - total * p / k))) + 1 for p in range(1, k)]
    edges = sorted(set([0, *cuts, len(idx)]))
    while len(edges) > 2:
        size = [int(c[b - 1]) - (int(c[a - 1]) if a else 0) for a, b in zip(edges, edges[1:])]
        q = int(np.argmin(size))
        if size[q] >= _SHARE_AGENTS:
            break
        # drop the cut between part q and its smaller neighbour
        left = q > 0 and (q == len(size) - 1 or size[q - 1] <= size[q + 1])
        del edges[q if left else q + 1]
    return [idx[a:b] for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _label_part(scenes, part: list[int], cfg: SyntheticConfig, seed: int, want: bool,
                size: int):
    """Label the scenes ``part`` (one (T, n_past, dt) group) in chunks of ``size``; the
    labels do not depend on the chunking."""
    d: list = []
    r: list = []
    sg: list | None = [] if want else None
    for k in range(0, len(part), size):
        d_, r_, sg_ = _annotate_chunk([scenes[i] for i in part[k: k + size]], cfg, seed, want)
        d += d_
        r += r_
        if sg is not None:
            sg += sg_
    return d, r, sg


def _fork_job(part: list[int]):
    """One share, in a forked worker, in chunks of at most ``_FORK_SUBCHUNK`` scenes (a forked
    process pays a page fault for every page it writes first: its working set is one
    chunk's temporaries, reused by the next chunk)."""
    scenes, cfg, seed, want = _FORK_STATE  # type: ignore[misc]
    return _label_part(scenes, part, cfg, seed, want, min(cfg.chunk_scenes, _FORK_SUBCHUNK))


def annotate(scenes: Sequence[Scene] | Iterable[Scene], config: SyntheticConfig | None = None,
             seed: int = 0, return_segments: bool = False, workers: int = 1) -> Annotation:
    """Run every filter and the chain over ``scenes``; see :class:`Annotation`.

    ``workers > 1`` splits each group of scenes into that many shares of near-equal
    trajectories: this process labels one while forked processes label the others (POSIX;
    elsewhere, or for fewer than ``_SHARE_AGENTS`` trajectories a share, it all runs here).
    The result does not depend on ``workers``.
    """
    global _FORK_STATE
    cfg = config or SyntheticConfig()
    scenes = list(scenes)
    desc: list[Any] = [None] * len(scenes)
    reasons: list[Any] = [None] * len(scenes)
    has_map = [bool(cfg.use_lanes and s.lanes) for s in scenes]
    segs: list[Any] | None = [None] * len(scenes) if return_segments else None
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(scenes):
        groups.setdefault((s.n_steps, s.n_past, round(s.dt, 9)), []).append(i)
    import multiprocessing as mp

    w = max(1, workers) if "fork" in mp.get_all_start_methods() else 1
    shares = []  # each group split into w parts of near-equal agents, at least _SHARE_AGENTS
    for idx in groups.values():
        shares += _split_by_agents(idx, [scenes[i].n_agents for i in idx], w)
    # fork only where two shares or more are worth it (groups of other time bases give
    # shares of their own, however small)
    if w > 1 and sum(sum(scenes[i].n_agents for i in sh) >= _SHARE_AGENTS
                     for sh in shares) > 1:
        w = min(w, len(shares))
        mine = list(range(0, len(shares), w))
        theirs = [k for k in range(len(shares)) if k % w]
        _FORK_STATE = (scenes, cfg, seed, return_segments)
        results: list[Any] = [None] * len(shares)
        try:
            with mp.get_context("fork").Pool(w - 1) as pool:
                pending = pool.map_async(_fork_job, [shares[k] for k in theirs], chunksize=1)
                for k in mine:
                    results[k] = _label_part(scenes, shares[k], cfg, seed, return_segments,
                                             cfg.chunk_scenes)
                for k, r in zip(theirs, pending.get()):
                    results[k] = r
        finally:
            _FORK_STATE = None
    else:
        results = [_label_part(scenes, part, cfg, seed, return_segments, cfg.chunk_scenes)
                   for part in shares]
    for part, (d, r, sg) in zip(shares, results):
        for j, i in enumerate(part):
            desc[i] = d[j]
            reasons[i] = r[j]
            if segs is not None:
                segs[i] = sg[j]
    return Annotation(desc, reasons, has_map, segs)


_DS_STATE: tuple | None = None  # what forked dataset workers read (set only around a pool)


def _label_rows(ds, rows: tuple[int, int], cfg: SyntheticConfig, seed: int):
    ann = annotate(ds.scenes(range(*rows)), cfg, seed)
    return ann.descriptions, ann.reasons, ann.has_map


def _dataset_job(rows: tuple[int, int]):
    """Read rows ``[a, b)`` of the dataset and label them, in a forked worker."""
    ds, cfg, seed = _DS_STATE  # type: ignore[misc]
    with gc_paused():
        return _label_rows(ds, rows, cfg, seed)


#: fewest trajectories per worker for which ``annotate_dataset`` forks: its workers read
#: their rows too, so a pool pays for itself at smaller shares than in :func:`annotate`
#: (``python bench/share_size.py --dataset``; see bench/README.md)
_DS_SHARE_AGENTS = 1024


def _dataset_agents(ds) -> int | None:
    """Trajectories in a dataset (its ``n_agents`` column), or None for an object without
    columns (a :class:`nlcap.data.SceneDataset` always has that one)."""
    column = getattr(ds, "column", None)
    if column is None:
        return None
    return int(np.sum(np.asarray(column("n_agents"), np.int64)))


def annotate_dataset(ds, config: SyntheticConfig | None = None, seed: int = 0,
                     workers: int = 1, batch: int = 2048, progress=None) -> Annotation:
    """:func:`annotate` of every scene of a :class:`nlcap.data.SceneDataset`, read and
    labelled ``batch`` rows at a time (memory: a batch of scenes per process; with workers,
    the batches are made equal, a whole number for each worker, and no larger than
    ``batch``).

    With ``workers > 1`` (POSIX fork), forked processes each read their batches from the
    memory-mapped table and label them, so reading is parallel too (for ``nlcap annotate``
    it takes longer than labelling); only as many as get ``_DS_SHARE_AGENTS`` trajectories
    each (by the dataset's ``n_agents`` column, where it has one), else it all runs here.
    The result does not depend on ``workers`` or ``batch``. ``progress(done_scenes)`` is
    called after each batch. A scene that cannot be read raises the dataset's error (it
    names the dataset, the row and the scene)."""
    global _DS_STATE
    cfg = config or SyntheticConfig()
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    n = len(ds)
    import multiprocessing as mp

    w = max(1, workers) if "fork" in mp.get_all_start_methods() else 1
    if w > 1:  # fork only where each worker gets _DS_SHARE_AGENTS trajectories or more
        agents = _dataset_agents(ds)
        if agents is not None:
            w = max(1, min(w, agents // _DS_SHARE_AGENTS))
    if w > 1 and n > 1:  # equal batches, a whole number per worker
        k = -(-n // batch)
        batch = -(-n // (-(-k // w) * w))
    ranges = [(k, min(n, k + batch)) for k in range(0, n, batch)]
    w = min(w, len(ranges))
    out = Annotation([], [], [])

    def add(part):
        d, r, h = part
        out.descriptions.extend(d)
        out.reasons.extend(r)
        out.has_map.extend(h)
        if progress is not None:
            progress(len(out.descriptions))

    with gc_paused():
        if w <= 1:
            for rows in ranges:
                add(_label_rows(ds, rows, cfg, seed))
            return out
        _DS_STATE = (ds, cfg, seed)
        try:
            with mp.get_context("fork").Pool(w) as pool:
                for part in pool.imap(_dataset_job, ranges, chunksize=1):  # in order
                    add(part)
        finally:
            _DS_STATE = None
    return out


def description_ids(scene: Scene, descriptions: Sequence[Sequence[str]], vocab,
                    max_agents: int = 4, max_len: int = 10) -> np.ndarray:
    """``[len(select_agents(scene)), max_len]`` token ids in slot order (what
    :func:`nlcap.data.collate` takes): ``<bos> tokens <eos> <pad>...``; all ``<pad>`` for an
    agent without a description. ``descriptions``: the scene's row of the column (all agents).
    """
    from ...data import select_agents

    if len(descriptions) != scene.n_agents:
        raise ValueError(f"scene {scene.scenario_id!r}: {len(descriptions)} descriptions for "
                         f"{scene.n_agents} agents")
    sel = select_agents(scene, max_agents)
    out = np.full((len(sel), max_len), vocab.pad_id, np.int64)
    for k, a in enumerate(sel):
        toks = list(descriptions[a])
        if toks:
            out[k] = vocab.encode(toks, max_len=max_len)
    return out


