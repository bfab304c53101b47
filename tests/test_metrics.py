import json
import warnings

import numpy as np
import pytest
from scipy.stats import gaussian_kde

from nlcap import metrics as M


def _straight(t=30, speed=1.0):
    x = np.arange(1, t + 1) * speed
    return np.stack([x, np.zeros(t)], -1)


def test_stationary_and_straight_k1():
    gt = _straight()
    valid = np.ones(30, bool)
    ade, fde = M.min_ade_fde(gt[None], gt, valid, 29)
    assert ade == 0 and fde == 0
    off = gt + np.array([0.0, 2.0])  # 2 m lateral offset everywhere
    ade, fde = M.min_ade_fde(off[None], gt, valid, 29)
    assert np.isclose(ade, 2.0) and np.isclose(fde, 2.0)
    still = np.zeros((1, 30, 2))
    ade, fde = M.min_ade_fde(still, gt, valid, 9)
    assert np.isclose(ade, np.mean(np.arange(1, 11))) and np.isclose(fde, 10.0)


def test_diagonal_k6_and_conventions_differ():
    gt = _straight()
    valid = np.ones(30, bool)
    # sample 0: perfect start, bad end; sample 1: bad start, perfect end
    s0 = gt.copy()
    s0[-1] += [0, 3.0]
    s1 = gt + np.linspace(1.0, 0.0, 30)[:, None] * np.array([0, 1.0])
    samples = np.stack([s0, s1] + [gt + 5.0] * 4)
    ade_i, fde_i = M.min_ade_fde(samples, gt, valid, 29, "independent")
    ade_a, fde_a = M.min_ade_fde(samples, gt, valid, 29, "argoverse")
    assert np.isclose(fde_i, 0.0) and np.isclose(fde_a, 0.0)
    assert np.isclose(ade_i, 3.0 / 30)  # sample 0's ADE
    assert np.isclose(ade_a, np.linspace(1, 0, 30).mean())  # ADE of the best-FDE sample
    diag = gt @ np.array([[np.cos(0.5), np.sin(0.5)], [-np.sin(0.5), np.cos(0.5)]])
    ade, _ = M.min_ade_fde(np.stack([diag] * 6), diag, valid, 29)
    assert ade == 0


def test_masking_and_bad_input():
    gt = _straight()
    valid = np.ones(30, bool)
    valid[29] = False
    _, fde = M.min_ade_fde(np.zeros((6, 30, 2)), gt, valid, 29)
    assert np.isnan(fde)
    valid = np.ones(30, bool)
    valid[:5] = False  # ADE over valid steps only
    pred = gt[None].copy()
    pred[0, :5] += 100
    ade, _ = M.min_ade_fde(pred, gt, valid, 29)
    assert ade == 0
    with pytest.raises(ValueError, match="do not match"):
        M.min_ade_fde(np.zeros((6, 20, 2)), gt, np.ones(30, bool), 9)
    with pytest.raises(ValueError, match="horizon"):
        M.min_ade_fde(np.zeros((6, 30, 2)), gt, np.ones(30, bool), 30)
    with pytest.raises(ValueError, match="convention"):
        M.min_ade_fde(np.zeros((6, 30, 2)), gt, np.ones(30, bool), 9, "best")
    assert M.nanmean_count(np.array([1.0, np.nan, 3.0])) == (2.0, 2)


def test_token_precision_penalises_saying_everything():
    ref = [["MoveFast"], ["Stop", "LaneKeep"], []]
    pred = [["MoveFast", "LaneKeep", "Stop", "TurnLeft"], ["Stop"], ["Stop"]]
    # 1 of 4 + 1 of 1; the agent without a reference is not scored
    assert M.token_precision(pred, ref) == (2 / 5, 5)
    assert M.token_recall(pred, ref)[0] == 2 / 3
    assert np.isnan(M.token_precision([[]], [["Stop"]])[0])


def test_token_recall_best_of_n():
    ref = [["MoveFast", "LaneKeep"], ["Stop"]]
    preds = [[["MoveFast"], ["LaneKeep", "MoveFast"], ["Stop"]],  # second sample: 2 of 2
             [["MoveSlow"], ["MoveSlow"], ["MoveSlow"]]]  # none: 0 of 1
    assert M.token_recall_best_of(preds, ref) == (2 / 3, 3)
    # N = 1 is the plain recall
    one = [[p[0]] for p in preds]
    assert M.token_recall_best_of(one, ref) == M.token_recall([p[0] for p in preds], ref)
    with pytest.raises(ValueError, match="predictions for"):
        M.token_recall_best_of(preds[:1], ref)


def test_token_recall_multiset_and_set():
    pred = [["TurnLeft", "Stop"], ["Follow", "Agent#2", "Follow"]]
    ref = [["TurnLeft", "TurnLeft"], ["Follow", "Agent#2", "Follow"]]
    assert M.token_recall(pred, ref, "multiset") == (4 / 5, 5)
    assert M.token_recall(pred, ref, "set") == (3 / 3, 3)
    r, n = M.token_recall([[]], [[]])
    assert np.isnan(r) and n == 0


def test_bleu_with_signature_and_variable_references():
    out = M.corpus_bleu(["the agent turns left", "the agent stops"],
                        [["the agent turns left"], ["the agent stops", "it stops"]])
    assert out["bleu"] > 99 and "nrefs:var" in out["signature"] and "version" in out["signature"]
    with pytest.raises(ValueError, match="at least one reference"):
        M.corpus_bleu(["x"], [[]])


def test_content_word_recall():
    r, n = M.content_word_recall([["agent", "slows", "down"]],
                                 [[["the", "agent", "slows", "down", "behind", "an", "agent"]]])
    assert n == 3 and np.isclose(r, 2 / 3)  # slows, down, behind


def test_paper_entropy_matches_scipy_per_step():
    rng = np.random.default_rng(1)
    s = rng.normal(size=(6, 3, 2)) * 3
    ours = M.sample_entropy(s[None], horizon=2, mode="paper", rng=np.random.default_rng(7))[0]
    # same jitter, then scipy's KDE per step
    jit = np.moveaxis(s, 1, 0) + np.random.default_rng(7).standard_normal((3, 6, 2))
    ref = []
    for t in range(3):
        k = gaussian_kde(jit[t].T)
        p = k(jit[t].T)
        ref.append(-(p * np.log(p)).sum())
    assert np.isclose(ours, np.mean(ref))


def test_kde_entropy_grows_with_spread_and_info_gain():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(50, 6, 30, 2))
    narrow = M.sample_entropy(base * 2.0, 29, "kde")  # wide enough that the 0.01 m^2 floor
    wide = M.sample_entropy(base * 16.0, 29, "kde")  # does not matter
    assert np.all(wide > narrow)
    # scaling by 8 adds 2 ln 8 nats of differential entropy in 2-D
    assert np.allclose(wide - narrow, 2 * np.log(8), atol=0.05)
    assert np.isclose(M.info_gain_bits(wide, narrow), 2 * np.log2(8), atol=0.1)


def test_kde_nll_matches_scipy_and_clips():
    rng = np.random.default_rng(2)
    ang = np.arange(6) / 6 * 2 * np.pi  # well-conditioned spread: the 0.01 m^2 floor is negligible
    ring = np.stack([np.cos(ang), np.sin(ang)], -1) * 3 + rng.normal(size=(6, 2)) * 0.1
    s = np.stack([ring, ring], 1)
    gt = np.array([[0.5, 1.0], [500.0, 500.0]])
    nll = M.kde_nll(s, gt, np.ones(2, bool), 1)
    k0 = gaussian_kde(s[:, 0].T)
    # step 0 is scipy's KDE (up to the 0.01 m^2 floor), step 1 is clipped at -20
    lp0 = np.log(k0(gt[0][:, None]))[0]
    assert np.isclose(nll, -(lp0 + -20.0) / 2, atol=0.02) and lp0 > -20


def test_per_token_breakdown():
    out = M.per_token_breakdown(np.array([1.0, 3.0, np.nan]),
                                [["TurnLeft"], ["TurnLeft", "Stop"], ["Stop"]])
    assert out == {"Stop": {"mean": 3.0, "count": 1}, "TurnLeft": {"mean": 2.0, "count": 2}}


def test_refusals_and_the_nll_floor():
    rng = np.random.default_rng(3)
    two = rng.normal(size=(1, 2, 3, 2))
    with pytest.raises(ValueError, match="at least 3 samples"):
        M.sample_entropy(two, 2, "paper", rng)
    assert np.isfinite(M.sample_entropy(two, 2, "kde")).all()  # the 0.01 m^2 floor
    with pytest.raises(ValueError, match="1 predictions for 2 reference lists"):
        M.content_word_recall([["a"]], [[["a"]], [["b"]]])
    with pytest.raises(ValueError, match="2 values for 1 reference lists"):
        M.per_token_breakdown(np.array([1.0, 2.0]), [["Stop"]])
    # N identical samples: a finite NLL through the floor (scipy's KDE is singular there)
    same = np.zeros((6, 2, 2))
    nll = M.kde_nll(same, np.zeros((2, 2)), np.ones(2, bool), 1)
    # the density of N(0, 0.01 I) at its mean: -ln(1 / (2 pi 0.01)) nats
    assert np.isclose(nll, -np.log(1 / (2 * np.pi * 0.01)))


def test_bleu_keeps_agent_tokens_whole():
    """The words are tokens already: Agent#3 for Agent#1 is a wrong word, not two right
    pieces of one (sacrebleu's 13a would split it into Agent # 3)."""
    refs = [["behind Agent#1 then turns left"]]
    right = M.corpus_bleu(["behind Agent#1 then turns left"], refs)
    assert right["bleu"] > 99 and "tok:none" in right["signature"]
    hyp = ["behind Agent#3 then turns left"]
    wrong = M.corpus_bleu(hyp, refs)
    wrong13a = M.corpus_bleu(hyp, refs, tokenize="13a")
    assert wrong["precisions"][0] == pytest.approx(100 * 4 / 5)  # Agent#3 is one wrong word
    assert wrong13a["precisions"][0] == pytest.approx(100 * 6 / 7)  # 13a: Agent, # match
    assert "tok:13a" in wrong13a["signature"]


def test_paper_entropy_warns_below_six_samples():
    x = np.random.default_rng(0).normal(size=(5, 4, 3, 2))
    with pytest.warns(UserWarning, match="N = 4"):
        M.sample_entropy(x, 2, "paper", np.random.default_rng(0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        M.sample_entropy(np.random.default_rng(0).normal(size=(5, 6, 3, 2)), 2, "paper")
        M.sample_entropy(x, 2, "kde")


def test_json_output_is_strict():
    from nlcap.cli import dumps_json

    out = dumps_json({"a": float("nan"), "b": [1.5, float("inf"), np.float32(2.0)],
                      "c": {"d": np.float64("nan"), "e": np.int64(3)}, "f": "NaN"})
    assert json.loads(out, parse_constant=lambda c: pytest.fail(f"bare {c} in {out}")) == {
        "a": None, "b": [1.5, None, 2.0], "c": {"d": None, "e": 3}, "f": "NaN"}


def test_miss_rate_is_argoverses_strictly_above_two_metres():
    fde = np.array([0.5, 2.0, 2.0001, 7.0, np.nan])
    rate, n = M.miss_rate(fde)
    assert n == 4 and rate == 0.5  # 2.0 exactly is a hit, NaN is left out
    assert M.miss_rate(fde, 0.1) == (1.0, 4)
    assert M.miss_rate(np.array([np.nan]))[1] == 0 and np.isnan(M.miss_rate(np.array([np.nan]))[0])
    # from min_ade_fde: the best of two samples decides (one endpoint 1 m off, one 5 m off)
    gt = np.zeros((1, 3, 2))
    pred = np.zeros((1, 2, 3, 2))
    pred[0, 0, -1] = (5.0, 0.0)
    pred[0, 1, -1] = (0.0, 1.0)
    _, f = M.min_ade_fde(pred, gt, np.ones((1, 3), bool), 2)
    assert M.miss_rate(f) == (0.0, 1)
    assert M.miss_rate(f, 0.5) == (1.0, 1)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="miss threshold"):
            M.miss_rate(fde, bad)
