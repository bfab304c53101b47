"""Evaluation of a trained run (or the constant-velocity baseline) on a dataset split.

Protocol (printed with every result): per-agent best of N = 6 samples over the selected
agents (focal first, up to 4) that are valid at t = 0; horizons 1 s and 3 s (steps
``round(1 / dt) - 1`` and ``round(3 / dt) - 1`` of the future, clipped to its length);
``independent`` minima by default, ``argoverse`` reported beside it. Entropy is conditional on
the most likely (argmax) description for language models; information gain is the entropy
with an all-``<pad>`` description minus that, in bits; ``entropy_joint`` and
``info_gain_joint_bits`` use instead the N joint samples, each decoded from its own sampled
sentence (the paper's evaluation samples that way). Token recall (multiset, micro-averaged
over agents with a reference): ``token_recall`` of the most likely sentence, and
``token_recall@N`` of the best of the N sampled sentences per agent (the min-of-N convention
applied to words), each beside its precision (``token_precision``; over all N samples,
``token_precision_sampled``), since recall alone rewards long sentences. The labeller's own
ceiling on these is measured by ``bench/recall_ceiling.py``.

Where the dataset has reference descriptions, the agents that have one are also scored on
their own (``described_agents``, ``minADE@3s_described`` / ``minFDE@3s_described``, for
every model, so rows compare on the same agents), and a language model is decoded twice
more for them: from its reference description (``..._reference_words``: what the words
are worth to the decoder when the generator says them right; per word as well,
``per_token_minFDE@3s_reference_words``) and from the empty one (``..._empty_words``);
the other agents keep sampled sentences. See :mod:`nlcap.metrics`.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from . import metrics as M
from .data import SceneDataset
from .train import ArrayCache, TokenSource, split_indices
from .vocab.base import UNK


def horizons(dt: float, n_future: int) -> dict[str, int]:
    return {f"{s}s": min(n_future - 1, int(round(s / dt)) - 1) for s in (1, 3)}


def constant_velocity(batch) -> np.ndarray:
    """K = 1 prediction ``[B, A, 1, T, 2]`` from the last observed displacement."""
    past = batch.past.numpy().astype(np.float64)
    pv = batch.past_valid.numpy()
    d = np.where((pv[..., -1] & pv[..., -2])[..., None], past[:, :, -1] - past[:, :, -2], 0.0)
    t = batch.future.shape[2]
    steps = np.arange(1, t + 1)[None, None, :, None]
    return (past[:, :, -1:, :] + d[:, :, None, :] * steps)[:, :, None]


@torch.no_grad()
def evaluate(ds: SceneDataset, model=None, *, split: str = "test", seed: int = 0,
             n_samples: int = 6, captions: str | None = None, max_scenes: int | None = None,
             entropy_mode: str = "kde", noise_scale: float = 1.0,
             miss_threshold: float = M.MISS_THRESHOLD_M) -> dict[str, Any]:
    """Metrics of ``model`` (None: constant velocity) on ``split`` of ``ds``.

    ``MR@1s`` / ``MR@3s``: the share of agents whose best endpoint is more than
    ``miss_threshold`` metres off (Argoverse's miss rate; 2 m by default). The 3 s metrics
    are over the ``agents`` valid at 3 s, the 1 s metrics over ``agents@1s``.

    ``noise_scale`` multiplies the model's latent noise in every pass (see
    :meth:`NlcapModel.forward`); 1 evaluates the model as trained.
    """
    from .data import BatchConfig

    idx = split_indices(ds)[split] if split != "all" else list(range(len(ds)))
    if max_scenes:
        idx = idx[:max_scenes]
    if not idx:
        raise ValueError(f"{ds.path}: no scenes in split {split!r}")
    M.check_miss_threshold(miss_threshold)  # before any work
    if model is None and noise_scale != 1.0:
        raise ValueError("constant velocity has no latent noise to scale")
    info = ds.info()
    if isinstance(info["dt"], list) or isinstance(info["n_past"], list):
        raise ValueError(f"{ds.path}: scenes of several time bases (dt {info['dt']}, "
                         f"{info['n_past']} past steps); evaluate one at a time")
    if model is not None:
        model.check_time_base(int(info["n_past"]), float(info["dt"]), str(ds.path))
    hz = horizons(float(info["dt"]), int(info["n_future"]))
    lang = model is not None and model.config.uses_language
    bcfg = model.config.batch_config() if model is not None else BatchConfig()
    vocab = getattr(model, "vocab", None) if model is not None else None
    tokens = None
    has_refs = captions is not None or "descriptions" in ds.columns
    if has_refs:
        from .vocab.base import SyntheticVocabulary

        v = vocab or SyntheticVocabulary()
        m = model.config.max_tokens if model is not None else 10
        tokens = TokenSource(ds, v, m, bcfg.max_agents, captions)
    cache = ArrayCache(ds, idx, bcfg, tokens)
    g = torch.Generator().manual_seed(seed)
    # the passes that condition on the reference words draw from their own stream, so the
    # other metrics stay what they are without them
    g_ref = torch.Generator().manual_seed(seed + 1_000_003)
    # the paper mode's jitter: one stream per quantity, so that a value does not depend on
    # which others were computed (the most likely description's entropy, reported in every
    # mode as entropy_paper_nats, draws from the seed's own stream, as it always has)
    rng = np.random.default_rng(seed)
    rng_pad = np.random.default_rng([seed, 1])
    rng_joint = np.random.default_rng([seed, 2])
    # entropies need N >= 2 samples, the paper's KDE N >= 3 (see nlcap.metrics)
    n_paper_ok = model is not None and n_samples >= 3
    ent_ok = model is not None and n_samples >= (3 if entropy_mode == "paper" else 2)
    if model is not None:
        model.eval()
    per: dict[str, list] = {k: [] for k in ("ade1i", "fde1i", "ade3i", "fde3i", "ade1a", "fde1a",
                                            "ade3a", "fde3a", "ent", "ent_paper", "ent_pad", "ent_joint",
                                            "nll", "ade3_desc", "fde3_desc", "ade3_ref", "fde3_ref",
                                            "ade3_empty", "fde3_empty", "fde3_ref_all",
                                            "att_peak", "att_uniform")}
    gen_words: list[list[str]] = []
    gen_samples: list[list[list[str]]] = []
    ref_words: list[list[str]] = []
    ref_all: list[list[list[str]]] = []
    ref_for_agent: list[list[str]] = []
    for k in range(0, len(cache), 64):
        rows = list(range(k, min(len(cache), k + 64)))
        b = cache.batch(rows)
        am = b.agent_mask.numpy()
        fut = b.future.numpy()
        fv = b.future_valid.numpy() & am[..., None]
        out = None
        if model is None:
            pred = constant_velocity(b)
        else:
            out = model(b, n_samples, generator=g, noise_scale=noise_scale)
            pred = out.trajectories.numpy()
        sampled_ids = out.token_ids.numpy() if out is not None and lang else None
        if lang and model.config.token_attention and out.token_attention is not None:
            # how peaked the token attention is: per agent-sample, the mean over future
            # steps of its largest weight, beside what uniform weights over the same
            # tokens (<bos>, words, <eos>) would give, 1 / k
            k = (out.token_ids != model.config.pad_id).sum(-1).numpy()  # [B, A, N]
            peak = out.token_attention.amax(-1).mean(-1).numpy()  # [B, A, N]
            ok = am[..., None] & (k > 0)
            per["att_peak"].append(peak[ok])
            per["att_uniform"].append(1.0 / k[ok])
        for hname, h, tag in (("1s", hz["1s"], "1"), ("3s", hz["3s"], "3")):
            for conv, c in (("independent", "i"), ("argoverse", "a")):
                ade, fde = M.min_ade_fde(pred, fut, fv, h, conv)
                per[f"ade{tag}{c}"].append(ade[am])
                per[f"fde{tag}{c}"].append(fde[am])
                if tag == "3" and c == "i":
                    ade3, fde3 = ade, fde  # the described agents' figures below
        sel_pred = pred
        greedy_ids = None
        if lang:
            gr = model(b, 1, generator=g, greedy=True, noise_scale=noise_scale)
            greedy_ids = gr.token_ids[:, :, 0]  # [B, A, M]
            cond = model(b, n_samples, generator=g, descriptions=greedy_ids,
                         noise_scale=noise_scale)
            pad = model(b, n_samples, generator=g, noise_scale=noise_scale,
                        descriptions=torch.zeros_like(greedy_ids))
            sel_pred = cond.trajectories.numpy()
            if ent_ok:
                # the paper mode's jitter comes from the seeded stream (the kde mode draws none)
                e_pad = M.sample_entropy(pad.trajectories.numpy(), hz["3s"], entropy_mode,
                                         rng_pad)
                per["ent_pad"].append(e_pad[am])
                # the N joint samples, each decoded from its own sampled sentence
                per["ent_joint"].append(M.sample_entropy(pred, hz["3s"], entropy_mode,
                                                         rng_joint)[am])
        described = None if b.tokens is None else b.has_tokens.numpy() & am
        if described is not None:
            per["ade3_desc"].append(ade3[described])
            per["fde3_desc"].append(fde3[described])
        if lang and described is not None:
            # the words' worth: the decoder reads each described agent's reference
            # description (an oracle generator), or the empty one, instead of its samples
            fde_ref = np.full(am.shape, np.nan)
            if described.any():
                for key, words in (("ref", b.tokens), ("empty", torch.zeros_like(b.tokens))):
                    o = model(b, n_samples, generator=g_ref, descriptions=words,
                              description_mask=b.has_tokens, noise_scale=noise_scale)
                    ade, fde = M.min_ade_fde(o.trajectories.numpy(), fut, fv, hz["3s"])
                    per[f"ade3_{key}"].append(ade[described])
                    per[f"fde3_{key}"].append(fde[described])
                    if key == "ref":
                        fde_ref = np.where(described, fde, np.nan)
            per["fde3_ref_all"].append(fde_ref[am])  # aligned with ref_for_agent
        if sel_pred.shape[2] >= 2:
            e_paper = M.sample_entropy(sel_pred, hz["3s"], "paper", rng)[am] if n_paper_ok \
                else np.full(int(am.sum()), np.nan)
            per["ent_paper"].append(e_paper)
            if ent_ok:  # in the paper mode the same values (one jitter draw, not two)
                per["ent"].append(e_paper if entropy_mode == "paper" else
                                  M.sample_entropy(sel_pred, hz["3s"], entropy_mode)[am])
            per["nll"].append(M.kde_nll(sel_pred, fut, fv, hz["3s"])[am])
        if tokens is not None:
            for r, row in enumerate(rows):
                scene_i = cache.indices[row]
                refs = tokens.all_refs[scene_i]
                for a in range(bcfg.max_agents):
                    if not am[r, a]:
                        continue
                    rr = refs[a] if a < len(refs) else []
                    ref_for_agent.append(rr[0] if rr else [])
                    if rr and greedy_ids is not None:
                        gen_words.append(model.vocab.decode(greedy_ids[r, a].tolist()))
                        gen_samples.append([model.vocab.decode(sampled_ids[r, a, j].tolist())
                                            for j in range(sampled_ids.shape[2])])
                        ref_words.append(rr[0])
                        ref_all.append(rr)
    cat = {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in per.items()}
    res: dict[str, Any] = {
        "model": "constant_velocity" if model is None else model.config.variant,
        "split": split, "scenes": len(idx), "agents": int(np.isfinite(cat["fde3i"]).sum()),
        "n_samples": 1 if model is None else n_samples, "convention": "independent",
        "horizon_steps": hz, "seed": seed,
    }
    if model is not None:
        res["noise_scale"] = float(noise_scale)
    if captions is not None:
        # over the whole dataset: the captions matched, and the references cut to max_tokens
        res["captions"] = dict(tokens.report)
    for tag in ("1", "3"):
        for c, name in (("i", ""), ("a", "_argoverse")):
            res[f"minADE@{tag}s{name}"] = M.nanmean_count(cat[f"ade{tag}{c}"])[0]
            res[f"minFDE@{tag}s{name}"] = M.nanmean_count(cat[f"fde{tag}{c}"])[0]
        res[f"MR@{tag}s"], n_at = M.miss_rate(cat[f"fde{tag}i"], miss_threshold)
        if tag == "1":  # the 3 s metrics are over ``agents``; those valid at 1 s may differ
            res["agents@1s"] = n_at
    res["miss_threshold_m"] = float(miss_threshold)
    if cat["ent"].size:
        res["entropy"] = M.nanmean_count(cat["ent"])[0]
        res["entropy_mode"] = entropy_mode
        res["entropy_units"] = "nats"
    if cat["ent_paper"].size and n_paper_ok:
        res["entropy_paper_nats"] = M.nanmean_count(cat["ent_paper"])[0]
    if cat["nll"].size:
        res["kde_nll"] = M.nanmean_count(cat["nll"])[0]
    if lang and cat["ent_pad"].size:
        res["info_gain_bits"] = M.info_gain_bits(cat["ent_pad"], cat["ent"])
        res["entropy_joint"] = M.nanmean_count(cat["ent_joint"])[0]
        res["info_gain_joint_bits"] = M.info_gain_bits(cat["ent_pad"], cat["ent_joint"])
    if lang and ref_words:
        res["token_recall"], res["token_recall_tokens"] = M.token_recall(gen_words, ref_words)
        res["token_recall_mode"] = "multiset"
        res["token_precision"] = M.token_precision(gen_words, ref_words)[0]
        res[f"token_recall@{n_samples}"] = M.token_recall_best_of(gen_samples, ref_words)[0]
        flat = [smp for smps in gen_samples for smp in smps]
        refs_n = [r for r, smps in zip(ref_words, gen_samples) for _ in smps]
        res["token_precision_sampled"] = M.token_precision(flat, refs_n)[0]
        res["sampled_tokens_per_sentence"] = float(np.mean([len(x) for x in flat])) if flat \
            else float("nan")
        if model.config.vocab_kind == "natural":
            # a generated <unk> (the captions' rare words are <unk> to the generator) is
            # scored as a word that matches nothing; how often it is said:
            said = [w for x in gen_words + flat for w in x]
            res["generated_unk_fraction"] = (sum(w == UNK for w in said) / len(said)) if said \
                else float("nan")
            b = M.corpus_bleu([" ".join(w) for w in gen_words],
                              [[" ".join(r) for r in rs] for rs in ref_all])
            res["bleu"], res["bleu_signature"] = b["bleu"], b["signature"]
            res["content_word_recall"] = M.content_word_recall(gen_words, ref_all)[0]
    if cat["att_peak"].size:
        res["token_attention_peak"] = float(cat["att_peak"].mean())
        res["token_attention_peak_uniform"] = float(cat["att_uniform"].mean())
        # the share of agent-samples whose peak is at least 1.5x the uniform weight
        res["token_attention_peaked"] = float((cat["att_peak"] >= 1.5 * cat["att_uniform"]).mean())
    if cat["fde3_desc"].size:
        # the agents with a reference description only, so that rows compare on them
        res["described_agents"] = int(np.isfinite(cat["fde3_desc"]).sum())
        for key, name in (("desc", "described"), ("ref", "reference_words"),
                          ("empty", "empty_words")):
            if cat[f"fde3_{key}"].size:
                res[f"minADE@3s_{name}"] = M.nanmean_count(cat[f"ade3_{key}"])[0]
                res[f"minFDE@3s_{name}"] = M.nanmean_count(cat[f"fde3_{key}"])[0]
    if tokens is not None and ref_for_agent:
        bd = M.per_token_breakdown(
            cat["fde3i"], [[w for w in r if w.lower() not in M.STOPWORDS] for r in ref_for_agent])
        res["per_token_minFDE@3s"] = bd
        if cat["fde3_ref_all"].size:
            res["per_token_minFDE@3s_reference_words"] = M.per_token_breakdown(
                cat["fde3_ref_all"],
                [[w for w in r if w.lower() not in M.STOPWORDS] for r in ref_for_agent])
    return res


def evaluate_run(run: str, ds: SceneDataset, **kw: Any) -> dict[str, Any]:
    from pathlib import Path

    from .model import NlcapModel

    p = Path(run)
    ck = p / "checkpoint" if (p / "checkpoint").is_dir() else p
    if not (ck / "config.json").exists():
        raise FileNotFoundError(f"{run}: no checkpoint (config.json) here")
    model = NlcapModel.from_pretrained(ck)
    return evaluate(ds, model, **kw)


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    cols = ["model", "minADE@1s", "minFDE@1s", "minADE@3s", "minFDE@3s", "MR@3s", "entropy",
            "info_gain_bits", "token_recall", "token_recall@6"]
    lines = [" | ".join(f"{c:>14s}" for c in cols)]
    for r in rows:
        vals = []
        for c in cols:
            v = r.get(c)
            vals.append(f"{v:>14s}" if isinstance(v, str) else
                        (f"{v:14.3f}" if isinstance(v, float) else f"{'-':>14s}"))
        lines.append(" | ".join(vals))
    return "\n".join(lines)
