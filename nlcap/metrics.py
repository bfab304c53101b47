"""Metrics: pure functions over arrays. Every table names the definition it used.

Displacement (per agent, best of N samples)
    ``min_ade_fde(pred, gt, valid, horizon, convention)``; two conventions:

    * ``"independent"``: minADE and minFDE are each the minimum over the samples, taken
      separately (Social-GAN, Trajectron++, the ETH/UCY tables, and the paper's own code).
    * ``"argoverse"``: the sample with the lowest FDE is chosen, and its ADE is reported
      (argoverse-api, HiVT, QCNet).

    The minimum is per agent (not per scene as in Social-GAN's evaluation). ADE averages the
    valid steps up to and including ``horizon`` (a step index into the future: 9 for 1 s and
    29 for 3 s at 10 Hz); FDE is at ``horizon`` and agents not valid there are excluded.

Miss rate (Argoverse 1 and 2's MR)
    ``miss_rate(fde, threshold)``: the share of agents whose best-of-N final displacement at
    the horizon is more than ``threshold`` metres (2 m, as argoverse-api and av2-api; an
    endpoint exactly 2 m off is not a miss). FDE is the minimum over the samples in both
    conventions, so the rate is one figure. WOMD's miss rate is another definition (lateral
    and longitudinal thresholds scaled by speed) and is not this one.

Token recall
    Micro-averaged: matched ground-truth tokens / all ground-truth tokens over the agents that
    have a reference (specials excluded). ``mode="multiset"`` (default) counts repeated
    tokens as often as they occur in both; ``mode="set"`` counts each distinct token once.

BLEU
    ``sacrebleu`` corpus BLEU over the vocabulary's own tokens (``tokenize="none"``: the
    words are already tokens, so ``Agent#2`` stays one word instead of 13a's three,
    ``Agent # 2``, which would give a wrong agent partial credit), with its signature. A
    generated ``<unk>`` is one word that matches nothing.

Entropy of the sampled futures (units named in the result)
    * ``"paper"``: the authors' computation — at each future step up to the horizon the N
      sampled points (metres) get N(0, 1) jitter, a Gaussian KDE with Scott's bandwidth is
      fitted (as ``scipy.stats.gaussian_kde``), and the value is ``-sum_i p(x_i) ln p(x_i)``
      over the samples, in nats, averaged over steps and agents. Not an entropy estimate in
      the strict sense, but comparable with the paper's table. It needs N >= 3: two points
      in 2-D always give a singular sample covariance (scipy then returns values near
      -1e9 instead of failing), so fewer samples are refused.
    * ``"kde"``: the resubstitution estimate ``-(1/N) sum_i ln p(x_i)`` of the differential
      entropy with the same KDE (no jitter; a 0.01 m^2 floor on the covariance), in nats.

    Information gain = entropy with an all-``<pad>`` description minus entropy with the
    generated one, reported in bits (divide nats by ln 2).

KDE NLL (Trajectron++ style)
    Per future step, a Gaussian KDE (Scott) over the N samples, evaluated at the ground truth,
    log density clipped below at -20, averaged over steps; reported as the negative, in nats.
    Unlike Trajectron++'s ``scipy.stats.gaussian_kde`` the kernel's covariance has a floor of
    0.01 m^2 added (as the ``kde`` entropy), so that N identical samples (a deterministic
    model, or latent noise scaled to 0) have a finite density instead of a singular
    kernel; for samples spread by a few centimetres this makes the NLL higher than
    Trajectron++'s (6 points drawn with a 5 cm standard deviation, ``default_rng(0)``, scored
    at their mean: -2.58 nats against scipy's -4.46).
"""

from __future__ import annotations

import warnings
from collections import Counter
from typing import Iterable, Sequence

import numpy as np

CONVENTIONS = ("independent", "argoverse")
ENTROPY_MODES = ("paper", "kde")
#: the paper's sample count; the paper-mode entropy warns below it
PAPER_ENTROPY_N = 6
LN2 = float(np.log(2.0))


# ----------------------------------------------------------------------------- displacement
def min_ade_fde(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, horizon: int,
                convention: str = "independent") -> tuple[np.ndarray, np.ndarray]:
    """Best-of-N ADE and FDE per agent.

    pred ``[..., N, T, 2]``, gt ``[..., T, 2]``, valid ``[..., T]`` (bool), horizon: step index
    (0-based) into T. Returns ade, fde ``[...]``, NaN where the agent is not valid at the
    horizon (exclude those with :func:`nanmean_count`).
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    valid = np.asarray(valid, bool)
    if pred.shape[:-3] != gt.shape[:-2] or pred.shape[-2:] != gt.shape[-2:]:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} do not match ([..., N, T, 2] vs "
                         "[..., T, 2])")
    if valid.shape != gt.shape[:-1]:
        raise ValueError(f"valid {valid.shape} must be gt's shape without the last axis")
    t = gt.shape[-1 - 1]
    if not 0 <= horizon < t:
        raise ValueError(f"horizon {horizon} outside 0..{t - 1}")
    h = horizon + 1
    err = np.linalg.norm(pred[..., :h, :] - gt[..., None, :h, :], axis=-1)  # [..., N, h]
    v = valid[..., None, :h]
    n_valid = v.sum(-1)
    ade_s = np.where(v, err, 0.0).sum(-1) / np.maximum(n_valid, 1)  # [..., N]
    fde_s = err[..., horizon]
    ok = valid[..., horizon]
    if convention == "independent":
        ade = ade_s.min(-1)
        fde = fde_s.min(-1)
    else:
        k = fde_s.argmin(-1)
        fde = np.take_along_axis(fde_s, k[..., None], -1)[..., 0]
        ade = np.take_along_axis(ade_s, k[..., None], -1)[..., 0]
    return np.where(ok, ade, np.nan), np.where(ok, fde, np.nan)


#: Argoverse's miss threshold (metres): a prediction misses when its best endpoint is farther
MISS_THRESHOLD_M = 2.0


def check_miss_threshold(threshold: float) -> None:
    """ValueError unless ``threshold`` is a positive, finite number of metres."""
    if not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"miss threshold must be a positive number of metres, got {threshold}")


def miss_rate(fde: np.ndarray, threshold: float = MISS_THRESHOLD_M) -> tuple[float, int]:
    """The share of agents with best-of-N ``fde [...]`` (from :func:`min_ade_fde`) above
    ``threshold`` metres, and how many agents it is over (NaN, agents not valid at the
    horizon, are left out; NaN when none is left)."""
    check_miss_threshold(threshold)
    x = np.asarray(fde, np.float64)
    m = np.isfinite(x)
    n = int(m.sum())
    return (float((x[m] > threshold).mean()) if n else float("nan")), n


def nanmean_count(x: np.ndarray) -> tuple[float, int]:
    x = np.asarray(x, np.float64)
    m = np.isfinite(x)
    return (float(x[m].mean()) if m.any() else float("nan")), int(m.sum())


# ----------------------------------------------------------------------------- language
def _recall_hits(p: Sequence[str], r: Sequence[str], mode: str) -> tuple[int, int]:
    """(reference tokens that ``p`` holds, reference tokens) for one agent."""
    if mode == "set":
        rs = set(r)
        return len(set(p) & rs), len(rs)
    cp, cr = Counter(p), Counter(r)
    return sum(min(n, cp[w]) for w, n in cr.items()), sum(cr.values())


def _check_mode(mode: str) -> None:
    if mode not in ("multiset", "set"):
        raise ValueError(f"mode must be 'multiset' or 'set', got {mode!r}")


def token_recall(pred: Sequence[Sequence[str]], ref: Sequence[Sequence[str]],
                 mode: str = "multiset") -> tuple[float, int]:
    """Micro-averaged recall of reference tokens in predictions; returns (recall, n_ref_tokens).

    Agents with an empty reference contribute nothing. Specials must already be stripped.
    """
    _check_mode(mode)
    if len(pred) != len(ref):
        raise ValueError(f"{len(pred)} predictions for {len(ref)} references")
    hit = total = 0
    for p, r in zip(pred, ref):
        h, n = _recall_hits(p, r, mode)
        hit += h
        total += n
    return (hit / total if total else float("nan")), total


def token_precision(pred: Sequence[Sequence[str]], ref: Sequence[Sequence[str]]
                    ) -> tuple[float, int]:
    """Micro-averaged multiset precision: the share of predicted tokens that the reference
    holds (over agents with a non-empty reference); returns (precision, n_pred_tokens).

    Recall alone rewards saying everything: a generator that lists every word recalls them
    all. Report this beside it.
    """
    if len(pred) != len(ref):
        raise ValueError(f"{len(pred)} predictions for {len(ref)} references")
    hit = total = 0
    for p, r in zip(pred, ref):
        if not r:
            continue
        cp, cr = Counter(p), Counter(r)
        hit += sum(min(n, cr[w]) for w, n in cp.items())
        total += sum(cp.values())
    return (hit / total if total else float("nan")), total


def token_recall_best_of(preds: Sequence[Sequence[Sequence[str]]], ref: Sequence[Sequence[str]],
                         mode: str = "multiset") -> tuple[float, int]:
    """Best-of-N token recall: for each agent, the sample whose description recalls the most
    reference tokens (the min-of-N convention of minADE applied to words), micro-averaged.

    ``preds[i]`` holds agent i's N sampled descriptions. With N = 1 this is
    :func:`token_recall`. Returns (recall, n_ref_tokens).
    """
    _check_mode(mode)
    if len(preds) != len(ref):
        raise ValueError(f"{len(preds)} predictions for {len(ref)} references")
    hit = total = 0
    for samples, r in zip(preds, ref):
        if not samples:
            raise ValueError("an agent with no sampled description")
        hit += max(_recall_hits(p, r, mode)[0] for p in samples)
        total += _recall_hits((), r, mode)[1]
    return (hit / total if total else float("nan")), total


#: Words left out of content-word recall (function words of caption English).
STOPWORDS = frozenset("""a an the of to in on at by for with from and or but is are was were be been
being it its this that these those as into onto than then there here while when because so
agent agents car vehicle""".split())


def content_word_recall(pred: Sequence[Sequence[str]], refs: Sequence[Sequence[Sequence[str]]]
                        ) -> tuple[float, int]:
    """Recall of reference content words (not in :data:`STOPWORDS`, agent tokens kept).

    With several references per agent, a word counts as recalled if the prediction holds it;
    every reference's content words are counted (micro average).
    """
    if len(pred) != len(refs):
        raise ValueError(f"{len(pred)} predictions for {len(refs)} reference lists")
    hit = total = 0
    for p, rs in zip(pred, refs):
        ps = set(p)
        for r in rs:
            words = [w for w in r if w.lower() not in STOPWORDS]
            total += len(words)
            hit += sum(w in ps for w in words)
    return (hit / total if total else float("nan")), total


def corpus_bleu(hyps: Sequence[str], refs: Sequence[Sequence[str]], tokenize: str = "none"
                ) -> dict:
    """sacrebleu corpus BLEU. ``refs[i]`` are the references of hypothesis i (any count),
    each a string of space-separated tokens. ``tokenize`` is sacrebleu's: ``"none"`` (the
    default) splits on spaces only, as fits tokens that a tokenizer has made already;
    ``"13a"`` is sacrebleu's default for detokenized text.

    Returns ``{"bleu", "signature", "n", "precisions"}`` (the 1- to 4-gram precisions, %).
    Hypotheses with fewer references than the most
    get ``None`` in the missing reference streams, which sacrebleu reads as "no reference"
    (its signature then says ``nrefs:var``).
    """
    from sacrebleu.metrics import BLEU

    if len(hyps) != len(refs):
        raise ValueError(f"{len(hyps)} hypotheses for {len(refs)} reference lists")
    k = max((len(r) for r in refs), default=0)
    if k == 0:
        raise ValueError("BLEU needs at least one reference")
    if any(len(r) == 0 for r in refs):
        raise ValueError("every hypothesis needs at least one reference")
    streams = [[r[j] if j < len(r) else None for r in refs] for j in range(k)]
    bleu = BLEU(tokenize=tokenize)
    res = bleu.corpus_score(list(hyps), streams)
    return {"bleu": float(res.score), "signature": str(bleu.get_signature()), "n": len(hyps),
            "precisions": [float(x) for x in res.precisions]}


# ----------------------------------------------------------------------------- KDE
def _scott_cov(x: np.ndarray, floor: float = 0.0) -> np.ndarray:
    """scipy.stats.gaussian_kde's kernel covariance for 2-D points ``[..., N, 2]``."""
    n = x.shape[-2]
    mu = x.mean(-2, keepdims=True)
    d = x - mu
    cov = np.einsum("...ni,...nj->...ij", d, d) / max(n - 1, 1)
    factor = n ** (-1.0 / (2 + 4))
    cov = cov * factor**2
    if floor > 0:
        cov = cov + floor * np.eye(2)
    return cov


def _kde_logpdf(points: np.ndarray, data: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """log of the Gaussian KDE of ``data [..., N, 2]`` with kernel ``cov [..., 2, 2]`` at
    ``points [..., Q, 2]``. Returns ``[..., Q]``."""
    inv = np.linalg.inv(cov)
    _, logdet = np.linalg.slogdet(cov)
    diff = points[..., :, None, :] - data[..., None, :, :]  # [..., Q, N, 2]
    m = np.einsum("...qni,...ij,...qnj->...qn", diff, inv, diff)
    n = data.shape[-2]
    logk = -0.5 * m - np.log(2 * np.pi) - 0.5 * logdet[..., None, None]
    mx = logk.max(-1, keepdims=True)
    return (mx[..., 0] + np.log(np.exp(logk - mx).sum(-1))) - np.log(n)


def sample_entropy(samples: np.ndarray, horizon: int, mode: str = "paper",
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """Entropy of sampled futures per agent, in nats (see the module docstring).

    samples ``[..., N, T, 2]`` in metres; averaged over steps 0..horizon. Returns ``[...]``.
    """
    if mode not in ENTROPY_MODES:
        raise ValueError(f"entropy mode must be one of {ENTROPY_MODES}, got {mode!r}")
    x = np.asarray(samples, np.float64)[..., : horizon + 1, :]
    if x.shape[-3] < 2:
        raise ValueError("entropy needs at least 2 samples per agent")
    if mode == "paper" and x.shape[-3] < 3:
        raise ValueError("the paper's entropy needs at least 3 samples per agent (two points "
                         "in 2-D give a singular KDE covariance)")
    if mode == "paper" and x.shape[-3] < PAPER_ENTROPY_N:
        warnings.warn(f"the paper's entropy with N = {x.shape[-3]} samples: below N = "
                      f"{PAPER_ENTROPY_N} nearly singular KDE covariances of a few agents "
                      "can decide the mean (see nlcap.metrics)", stacklevel=2)
    x = np.moveaxis(x, -2, -3)  # [..., T, N, 2]
    if mode == "paper":
        rng = rng or np.random.default_rng(0)
        x = x + rng.standard_normal(x.shape)
        cov = _scott_cov(x)
        logp = _kde_logpdf(x, x, cov)  # [..., T, N]
        p = np.exp(logp)
        h = -(p * logp).sum(-1)
    else:
        cov = _scott_cov(x, floor=0.01)
        h = -_kde_logpdf(x, x, cov).mean(-1)
    return h.mean(-1)


def kde_nll(samples: np.ndarray, gt: np.ndarray, valid: np.ndarray, horizon: int,
            clip: float = -20.0) -> np.ndarray:
    """Trajectron++-style KDE NLL of the ground truth per agent, nats (NaN if no valid step).

    samples ``[..., N, T, 2]``, gt ``[..., T, 2]``, valid ``[..., T]``.
    """
    x = np.moveaxis(np.asarray(samples, np.float64)[..., : horizon + 1, :], -2, -3)
    g = np.asarray(gt, np.float64)[..., : horizon + 1, None, :]  # [..., T, 1, 2]
    v = np.asarray(valid, bool)[..., : horizon + 1]
    cov = _scott_cov(x, floor=0.01)
    lp = np.maximum(_kde_logpdf(g, x, cov)[..., 0], clip)  # [..., T]
    n = v.sum(-1)
    s = np.where(v, lp, 0.0).sum(-1)
    return np.where(n > 0, -s / np.maximum(n, 1), np.nan)


def info_gain_bits(entropy_pad_nats: np.ndarray, entropy_gen_nats: np.ndarray) -> float:
    """Mean entropy with an all-``<pad>`` description minus with the generated one, in bits."""
    a = np.asarray(entropy_pad_nats, np.float64)
    b = np.asarray(entropy_gen_nats, np.float64)
    m = np.isfinite(a) & np.isfinite(b)
    return float((a[m] - b[m]).mean() / LN2) if m.any() else float("nan")


def per_token_breakdown(values: np.ndarray, refs: Iterable[Sequence[str]]) -> dict[str, dict]:
    """Mean of a per-agent value (e.g. minFDE) over agents whose reference holds each token.

    Returns ``{token: {"mean": float, "count": int}}``; NaN values are excluded.
    """
    values = np.asarray(values, np.float64)
    refs = list(refs)
    if len(values) != len(refs):
        raise ValueError(f"{len(values)} values for {len(refs)} reference lists")
    sums: dict[str, float] = {}
    counts: dict[str, int] = {}
    for v, r in zip(values, refs):
        if not np.isfinite(v):
            continue
        for tok in set(r):
            sums[tok] = sums.get(tok, 0.0) + float(v)
            counts[tok] = counts.get(tok, 0) + 1
    return {t: {"mean": sums[t] / counts[t], "count": counts[t]} for t in sorted(sums)}
