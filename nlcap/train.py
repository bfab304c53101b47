"""Training: Adam, min-of-N ADE + caption cross-entropy + GAN, rebalanced epochs, atomic
checkpoints, exact resume, TensorBoard logs, and DDP through ``torchrun``.

    nlcap train --data DIR --vocab synthetic --out RUN [--epochs E] [--seed S] [--resume]
    torchrun --nproc_per_node 2 -m nlcap.train --data DIR --vocab synthetic --out RUN

A run folder holds ``config.json`` / ``train_config.yaml`` (the full configuration),
``checkpoint/`` (the model in the Hugging Face pattern, loadable with
``NlcapModel.from_pretrained``), ``trainer_state.pt`` (optimisers and RNG, loaded with
``weights_only=True``), ``trainer_state.json`` (epoch, history) and ``tb/`` (TensorBoard).
Every checkpoint is written beside the old one and renamed into place.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from .data import Batch, BatchConfig, SceneDataset, collate, gc_paused, load_scenes
from .splits import SPLITS, split_group, split_of  # noqa: F401 (split_group re-exported)


# ----------------------------------------------------------------------------- config
@dataclass
class TrainConfig:
    data: str = ""
    out: str = ""
    vocab: str = "synthetic"  # synthetic | natural
    captions: str | None = None  # captions dataset (natural vocabulary)
    vocab_dir: str | None = None  # a built natural vocabulary (nlcap vocab build)
    decoder: str = "ours"  # ours | lstm | mha
    no_attention: bool = False
    no_agent_attention: bool = False
    epochs: int = 10
    seed: int = 0
    batch_size: int = 32
    lr: float = 1e-3
    betas: tuple[float, float] = (0.5, 0.999)
    disc_lr_factor: float = 0.25
    n_samples: int = 6
    gan: bool = True
    dropout: float = 0.2
    tau_start: float = 1.0
    tau_end: float = 0.5
    # Probability that a described agent's decoder reads its reference description instead
    # of a sample, per training batch (with description_dropout, at most 1). The paper uses
    # 0. Without it, words whose meanings mirror each other (TurnLeft / TurnRight) can be
    # learned swapped, since both mappings give the same min-of-N loss (tests/test_model.py;
    # 0.25 learned the right one); and at 0.25 the decoder learned to all but ignore the
    # words (its minFDE@3s from the reference words was within 1% of that from none, on
    # 20.8k SUMO windows). At 0.9 it reads them, and ``ours`` had the lowest validation
    # min-ADE of 0.25 / 0.6 / 0.9 (README, "Teacher forcing").
    teacher_forcing: float = 0.9
    # Probability that an agent's decoder reads the empty description (per batch): the empty
    # description learns to mean "no words", which information gain compares against.
    description_dropout: float = 0.1
    rebalance: bool = True
    max_train_scenes: int | None = None
    # which scenes of ``data`` train: "train" = the hash split's train part (split_of);
    # "all" = every scene (for data whose split is given by its folders, e.g. ETH/UCY)
    train_split: str = "train"
    val_data: str | None = None  # a separate validation dataset (all its scenes)
    device: str = "cpu"
    # model settings over the paper's defaults (any NlcapConfig field, e.g. sentence_hidden)
    model: dict = dataclasses.field(default_factory=dict)
    log_every: int = 20
    progress: bool = True

    @property
    def variant(self) -> str:
        if self.decoder != "ours":
            if self.no_attention or self.no_agent_attention:
                raise ValueError("--no-attention / --no-agent-attention apply to --decoder ours")
            return self.decoder
        if self.no_attention:
            return "ours_no_attention"
        if self.no_agent_attention:
            return "ours_no_agent_attention"
        return "ours"

    def validate(self) -> None:
        if self.vocab not in ("synthetic", "natural"):
            raise ValueError(f"--vocab must be synthetic or natural, got {self.vocab!r}")
        if self.decoder not in ("ours", "lstm", "mha"):
            raise ValueError(f"--decoder must be ours, lstm or mha, got {self.decoder!r}")
        _ = self.variant
        for k in ("epochs", "batch_size", "n_samples"):
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be positive, got {getattr(self, k)}")
        if self.train_split not in ("train", "all"):
            raise ValueError(f"train_split must be train or all, got {self.train_split!r}")
        if self.model:
            import inspect

            from .model import NlcapConfig

            known = set(inspect.signature(NlcapConfig.__init__).parameters) - {"self", "kwargs"}
            bad = sorted(set(self.model) - known)
            if bad:
                raise ValueError(f"unknown model settings {bad}; see nlcap.model.NlcapConfig")
        if self.vocab == "natural" and not self.captions:
            raise ValueError("--vocab natural needs --captions DIR (from nlcap captions import)")

    @classmethod
    def from_yaml(cls, path: str | os.PathLike, **overrides: Any) -> "TrainConfig":
        import yaml

        try:
            d = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise ValueError(f"{path}: cannot read the configuration ({e})") from None
        known = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"{path}: unknown settings {bad}")
        d.update({k: v for k, v in overrides.items() if v is not None})
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d)


def split_indices(ds: SceneDataset) -> dict[str, list[int]]:
    """Row indices of ``ds`` per split (:func:`nlcap.splits.split_of` of each scenario id)."""
    out: dict[str, list[int]] = {s: [] for s in SPLITS}
    for i, sid in enumerate(ds.column("scenario_id")):
        out[split_of(sid)].append(i)
    return out


# ----------------------------------------------------------------------------- language
class TokenSource:
    """Reference descriptions per scene as ``[A_selected, M]`` ids in slot order.

    synthetic: the ``descriptions`` column written by ``nlcap annotate`` (for each scene
    agent, a list of words; ``Agent#k`` refers to slot k of :func:`select_agents`).
    natural: the first caption (with words) of each agent from a captions dataset (``nlcap
    captions import``), tokenized by the natural vocabulary; all captions are kept for BLEU.

    A caption is matched to the scene dataset by ``(scenario_id, track_id)``; when none of
    the captions matches, the captions belong to other scenes and this refuses
    (``ValueError`` naming both paths). The agents' slots are *recomputed* from these scenes
    and ``max_agents`` (the model's), not read from the captions dataset: "agent K" must
    become the ``Agent#k`` of the slot the model gives that agent now, and the slots stored
    at import are those of the import's ``--max-agents`` and scenes, which may differ (then
    a stored slot can name an agent the model does not see, or miss one it does). The
    captions whose stored slots differ are counted (``slots_recomputed``).

    ``report`` (also :meth:`summary_line`): what was matched, and the descriptions longer
    than the ``M - 2`` content tokens a description has, which :meth:`ids` cuts
    (``targets_truncated``, ``target_tokens_cut``, ``longest_target``).
    """

    def __init__(self, ds: SceneDataset, vocab, max_tokens: int, max_agents: int = 4,
                 captions: str | None = None):
        self.vocab = vocab
        self.m = max_tokens
        self.max_agents = max_agents
        self.words: list[list[list[str]] | None] = []  # per scene, per slot: words
        self.all_refs: list[list[list[list[str]]]] = []  # per scene, per slot: references
        self.report: dict[str, Any] = {"source": "captions" if captions else "descriptions",
                                       "max_tokens": max_tokens, "max_agents": max_agents}
        meta_rows = None
        if not captions and "descriptions" not in ds.columns:
            raise ValueError(f"{ds.path}: no descriptions; run `nlcap annotate {ds.path}` first "
                             "(or pass captions for the natural vocabulary)")
        with gc_paused():  # hundreds of thousands of word lists, no cycles
            scenes = ds.agent_slots(max_agents)
            if captions:
                by_key = _load_captions(captions, vocab, ds, scenes, max_agents, self.report)
            else:
                by_key = None
                meta_rows = ds.column("descriptions")
            self._fill(scenes, meta_rows, by_key)
        self._count()

    def _fill(self, scenes, meta_rows, by_key) -> None:
        for i, (sid, tracks, sel) in enumerate(scenes):
            if by_key is None:
                per_agent = meta_rows[i] or []
                slots = [list(per_agent[a]) if a < len(per_agent) and per_agent[a] else []
                         for a in sel]
                refs = [[w] if w else [] for w in slots]
            else:
                refs = [by_key.get((sid, tracks[a]), []) for a in sel]
                slots = [r[0] if r else [] for r in refs]
            self.words.append(slots if any(slots) else None)
            self.all_refs.append(refs)

    def _count(self) -> None:
        room = self.m - 2
        lens = [len(x) for w in self.words if w is not None for x in w if x]
        over = [n - room for n in lens if n > room]
        self.report.update({
            "scenes": len(self.words), "scenes_described": int(self.described().sum()),
            "agents_described": len(lens), "targets_truncated": len(over), "target_tokens_cut": int(sum(over)),
            "longest_target": max(lens, default=0),
            "references_truncated": sum(len(x) > room for refs in self.all_refs
                                        for r in refs for x in r)})

    def summary_line(self) -> str:
        r = self.report
        head = ""
        if r["source"] == "captions":
            head = (f"captions {r['captions_path']}: {r['captions_matched']} of "
                    f"{r['captions']} match an agent of {r['scenes_path']} "
                    f"({r['captions_selected']} of a selected agent); ")
            if r.get("slots_recomputed"):
                head += (f"agent slots recomputed for {r['slots_recomputed']} captions "
                         f"(imported with max_agents {r['captions_max_agents']}); ")
            if r.get("scenes_fingerprint_match") is False:
                head += "the captions were imported against other scenes (fingerprint); "
        t = r["agents_described"]
        share = f" ({100 * r['targets_truncated'] / t:.0f} %)" if t else ""
        return (f"{head}{r['agents_described']} agents in {r['scenes_described']} of "
                f"{r['scenes']} scenes described; {r['targets_truncated']} of {t} "
                f"descriptions{share} cut to max_tokens - 2 = {self.m - 2} words "
                f"({r['target_tokens_cut']} words lost, longest {r['longest_target']}; set "
                "model: {max_tokens: N} in the training config for more)")

    def ids(self, i: int) -> np.ndarray | None:
        w = self.words[i]
        if w is None:
            return None
        return np.array([self.vocab.encode(x, self.m) if x else [0] * self.m for x in w],
                        np.int64)

    def described(self) -> np.ndarray:
        return np.array([w is not None for w in self.words], bool)


def _load_captions(path: str, vocab, ds: SceneDataset, scenes, max_agents: int,
                   report: dict[str, Any]) -> dict[tuple[str, str], list[list[str]]]:
    """All captions per (scenario, track) that match an agent of ``ds``, tokenized with the
    agents' slots recomputed from ``scenes`` (``ds.agent_slots(max_agents)``; ``agent K``
    -> ``Agent#k`` of that agent's slot); the counts go into ``report``."""
    from .annotation.captions import load_captions
    from .vocab.natural import tokenize_many

    cs = load_captions(path)
    slots_of: dict[str, tuple[tuple[str, ...], list[int]]] = {}
    for sid, tracks, sel in scenes:
        if sid not in slots_of:  # the first scene of an id counts, as at import
            sl = [-1] * len(tracks)
            for slot, a in enumerate(sel):
                sl[a] = slot
            slots_of[sid] = (tracks, sl)
    rows, slots, changed, selected = [], [], 0, 0
    for r in cs:
        hit = slots_of.get(r["scenario_id"])
        if hit is None or str(r["track_id"]) not in hit[0]:
            continue
        tracks, sl = hit
        rows.append(r)
        slots.append(sl)
        changed += r["agent_slots"] is not None and list(r["agent_slots"]) != sl
        selected += sl[tracks.index(str(r["track_id"]))] >= 0
    imported = cs.summary.get("scenes") or {}
    fp_now, fp_then = ds.summary.get("fingerprint"), imported.get("fingerprint")
    report.update({
        "captions_path": str(path), "scenes_path": str(ds.path), "captions": len(cs),
        "captions_matched": len(rows), "captions_selected": selected,
        "captions_max_agents": cs.summary.get("max_agents"), "slots_recomputed": changed,
        "scenes_fingerprint_match": None if not (fp_now and fp_then) else fp_now == fp_then})
    if not rows:
        raise ValueError(
            f"{path}: none of its {len(cs)} captions matches an agent (scenario_id, track_id) "
            f"of the scenes {ds.path}"
            + (f" (the captions were imported against {imported['path']})"
               if imported.get("path") else " (they were imported without scenes)")
            + "; import the captions against these scenes (nlcap captions import --scenes)")
    toks = tokenize_many([r["caption"] for r in rows], slots)
    out: dict[tuple[str, str], list[list[str]]] = {}
    no_words = 0
    for r, t in zip(rows, toks):
        if t:  # a caption with no words (imported before they were rejected) is no reference
            out.setdefault((r["scenario_id"], str(r["track_id"])), []).append(list(t))
        else:
            no_words += 1
    report["captions_no_words"] = no_words
    return out


def build_vocab(cfg: TrainConfig):
    from .vocab.base import SyntheticVocabulary, load_vocabulary

    if cfg.vocab == "synthetic":
        return SyntheticVocabulary(), None
    if not cfg.vocab_dir:
        raise ValueError("--vocab natural needs --vocab-dir (from nlcap vocab build)")
    import nlcap.vocab.natural  # noqa: F401  (registers the kind)
    from .vocab.embeddings import EMBEDDINGS_FILE, load_embeddings

    v = load_vocabulary(cfg.vocab_dir)
    emb = load_embeddings(cfg.vocab_dir) if (Path(cfg.vocab_dir) / EMBEDDINGS_FILE).is_file() \
        else None
    return v, emb


# ----------------------------------------------------------------------------- batches
class ArrayCache:
    """All scenes of a split collated once into padded tensors; batches are index views."""

    def __init__(self, ds: SceneDataset, indices: Sequence[int], bcfg: BatchConfig,
                 tokens: TokenSource | None):
        parts = []
        idx = list(indices)
        with gc_paused():  # scenes, lanes and arrays: no cycles
            for k in range(0, len(idx), 256):
                chunk = idx[k: k + 256]
                toks = None if tokens is None else [tokens.ids(i) for i in chunk]
                if toks is not None and all(t is None for t in toks):
                    toks = [np.zeros((1, tokens.m), np.int64)] + toks[1:]  # keep the columns
                parts.append(collate(ds.scenes(chunk), bcfg, toks))
        self.indices = idx
        self.fields: dict[str, torch.Tensor | None] = {}
        for f in dataclasses.fields(Batch):
            vals = [getattr(p, f.name) for p in parts]
            if any(v is None for v in vals):
                self.fields[f.name] = None
                continue
            if f.name == "tokens":
                m = max(v.shape[-1] for v in vals)
                vals = [torch.nn.functional.pad(v, (0, m - v.shape[-1])) for v in vals]
            self.fields[f.name] = torch.cat(vals)

    def __len__(self) -> int:
        return len(self.indices)

    def batch(self, rows: Sequence[int] | torch.Tensor) -> Batch:
        r = torch.as_tensor(rows, dtype=torch.long)
        return Batch(**{k: (None if v is None else v[r]) for k, v in self.fields.items()})


def epoch_order(described: np.ndarray, seed: int, epoch: int, rebalance: bool) -> np.ndarray:
    """Row order for one epoch. Rebalanced: half described, half not, drawn with
    replacement (the paper's scheme); plain: a permutation."""
    rng = np.random.default_rng([seed, epoch, 13])
    n = len(described)
    yes, no = np.flatnonzero(described), np.flatnonzero(~described)
    if not rebalance or len(yes) == 0 or len(no) == 0:
        return rng.permutation(n)
    half = n // 2
    rows = np.concatenate([rng.choice(yes, half), rng.choice(no, n - half)])
    return rng.permutation(rows)


# ----------------------------------------------------------------------------- trainer
def _dist(device: str = "cpu") -> tuple[int, int, str]:
    """(rank, world size, this rank's device). Under torchrun a CUDA run puts each rank on
    its own GPU (``LOCAL_RANK``) with NCCL; a CPU run uses gloo."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        import torch.distributed as dist

        cuda = str(device).startswith("cuda")
        if cuda:
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            device = f"cuda:{local}"
        if not dist.is_initialized():
            dist.init_process_group("nccl" if cuda else "gloo")
        return dist.get_rank(), dist.get_world_size(), device
    return 0, 1, device


def rank_rows(order: np.ndarray, rank: int, world: int) -> np.ndarray:
    """This rank's share of an epoch's rows: every rank gets the same number (the order is
    wrapped round to a multiple of ``world``, as ``DistributedSampler`` pads), so every rank
    runs the same number of steps and DDP's collectives match."""
    if world == 1:
        return order
    per = -(-len(order) // world)
    pad = per * world - len(order)
    if pad:
        order = np.concatenate([order, np.resize(order, pad)])
    return order[rank::world]


class _GenStep(torch.nn.Module):
    """Wraps the generator loss in a forward() so that DDP can synchronise it."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, batch, mode: str):
        if mode == "gen":
            return self.model.compute_losses(batch).total
        return self.model.discriminator_loss(batch)


def make_model(cfg: TrainConfig, vocab, emb, n_past: int = 20, n_future: int = 30,
               dt: float | None = None):
    from .model import NlcapConfig, NlcapModel

    over: dict[str, Any] = {"dropout": cfg.dropout, "n_samples": cfg.n_samples,
                            "teacher_forcing": cfg.teacher_forcing,
                            "description_dropout": cfg.description_dropout,
                            "past_steps": n_past, "future_steps": n_future, "dt": dt}
    if not cfg.gan:
        over["gan_weight"] = 0.0
    if emb is not None:
        over["pretrained_embedding_dim"] = int(emb.shape[1])
    over.update(cfg.model)
    mcfg = NlcapConfig.for_vocabulary(vocab, variant=cfg.variant, **over)
    return NlcapModel(mcfg, vocab=vocab, pretrained_embeddings=emb)


def _atomic_dir(final: Path, write) -> None:
    tmp = final.parent / f".{final.name}.tmp"
    old = final.parent / f".{final.name}.old"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write(tmp)
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


#: settings a resumed run may change: where it runs and logs, how long, and where its data
#: lies (the same data may have moved)
RESUME_MAY_CHANGE = frozenset({"out", "epochs", "progress", "log_every", "device", "data",
                               "val_data"})


def check_resume_settings(cfg: TrainConfig, saved_file: Path) -> None:
    """Refuse to resume a run with settings other than those it was started with (saved in
    its ``train_config.json``), except :data:`RESUME_MAY_CHANGE`: the continued run would
    silently train differently from what its folder records, e.g. after a default changed
    between versions. Settings newer than the saved file (absent from it) are not checked."""
    if not saved_file.exists():
        return
    saved = json.loads(saved_file.read_text())
    now = json.loads(json.dumps(asdict(cfg), default=str))  # tuples as lists, like the file
    diff = {k: (saved[k], now[k]) for k in saved
            if k in now and k not in RESUME_MAY_CHANGE and saved[k] != now[k]}
    if diff:
        said = ", ".join(f"{k}: saved {a!r}, now {b!r}" for k, (a, b) in sorted(diff.items()))
        raise ValueError(f"{saved_file.parent}: --resume with settings other than the run's "
                         f"({said}); pass the saved ones (e.g. in a --config YAML file) to "
                         "continue it")


def train(cfg: TrainConfig, resume: bool = False) -> dict[str, Any]:
    """Train one model; returns the final trainer state (history of losses per epoch)."""
    cfg.validate()
    rank, world, dev = _dist(cfg.device)
    out = Path(cfg.out)
    state_json = out / "trainer_state.json"
    if out.exists() and any(out.iterdir()) and not resume:
        raise FileExistsError(f"{out} already holds a run (pass --resume to continue it)")
    if resume and state_json.exists():
        check_resume_settings(cfg, out / "train_config.json")
    torch.manual_seed(cfg.seed)
    ds = load_scenes(cfg.data)
    vocab, emb = build_vocab(cfg)
    info = ds.info()
    if isinstance(info["n_past"], list) or isinstance(info["n_future"], list):
        raise ValueError(f"{cfg.data}: scenes of several horizons {info['n_past']} / "
                         f"{info['n_future']}; convert with one --past/--future")
    if isinstance(info["dt"], list):
        raise ValueError(f"{cfg.data}: scenes of several time steps {info['dt']} s; train on "
                         "one at a time")
    model = make_model(cfg, vocab, emb, info["n_past"], info["n_future"],
                       float(info["dt"])).to(dev)
    splits = split_indices(ds)
    pool = list(range(len(ds))) if cfg.train_split == "all" else splits["train"]
    train_idx = pool[: cfg.max_train_scenes] if cfg.max_train_scenes else pool
    if not train_idx:
        raise ValueError(f"{cfg.data}: no training scenes (the split keeps each split group "
                         "whole, nlcap.splits: a dataset of one SUMO chunk may hold none)")
    bcfg = model.config.batch_config() if hasattr(model.config, "batch_config") else BatchConfig()
    uses_lang = model.config.uses_language
    tokens = TokenSource(ds, vocab, model.config.max_tokens, bcfg.max_agents, cfg.captions) \
        if (uses_lang or cfg.vocab == "synthetic") and _has_language(ds, cfg) else None
    if tokens is not None and rank == 0 and cfg.progress:
        print(f"nlcap train: {tokens.summary_line()}", file=sys.stderr)
    cache = ArrayCache(ds, train_idx, bcfg, tokens)
    if cfg.val_data:
        vds = load_scenes(cfg.val_data)
        vi = vds.info()
        if (vi["n_past"], vi["n_future"]) != (info["n_past"], info["n_future"]) \
                or isinstance(vi["dt"], list) or abs(float(vi["dt"]) - float(info["dt"])) > 1e-6:
            raise ValueError(f"{cfg.val_data}: horizons {vi['n_past']} / {vi['n_future']} "
                             f"steps of {vi['dt']} s differ from {cfg.data}'s "
                             f"({info['n_past']} / {info['n_future']} of {info['dt']} s)")
        val = ArrayCache(vds, range(len(vds)), bcfg, None)
    else:
        val_idx = splits["val"]
        if not val_idx:  # few split groups (one SUMO chunk, one log): say so, never silently
            val_idx = train_idx[:32]
            if rank == 0:
                print(f"nlcap train: {cfg.data} has no scene in the val split (it is by split "
                      f"group, nlcap.splits); validating on {len(val_idx)} training scenes "
                      "(pass --val-data for a real validation set)", file=sys.stderr)
        val = ArrayCache(ds, val_idx, bcfg, tokens)
    described = tokens.described()[train_idx] if tokens else np.zeros(len(train_idx), bool)

    opt_g = torch.optim.Adam(model.generator_parameters(), lr=cfg.lr, betas=cfg.betas)
    opt_d = torch.optim.Adam(model.discriminator_parameters(), lr=cfg.lr * cfg.disc_lr_factor,
                             betas=cfg.betas)
    state: dict[str, Any] = {"epoch": 0, "step": 0, "history": []}
    if resume and state_json.exists():
        from .model import NlcapModel

        state = json.loads(state_json.read_text())
        ck, ck_old = out / "checkpoint", out / ".checkpoint.old"
        if not ck.exists() and ck_old.exists():  # stopped between _atomic_dir's two renames
            os.replace(ck_old, ck)
        ts = torch.load(out / "trainer_state.pt", weights_only=True)
        _check_saved_epochs(out, state, ts)
        loaded = NlcapModel.from_pretrained(ck)
        model.load_state_dict(loaded.state_dict())
        opt_g.load_state_dict(ts["opt_g"])
        opt_d.load_state_dict(ts["opt_d"])
        torch.set_rng_state(ts["torch_rng"])
        if "cuda_rng" in ts and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(ts["cuda_rng"])
    elif rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=1))
    if tokens is not None:  # what the descriptions matched and how many were cut
        state["language"] = tokens.report
    elif uses_lang:
        state["language"] = None
        if rank == 0:
            print(f"nlcap train: warning: {cfg.data} has no descriptions (run nlcap annotate, "
                  "or pass --captions); the words of this language model get no caption "
                  "loss and learn no meaning", file=sys.stderr)
    state["val_scenes"] = {"source": "val_data" if cfg.val_data else
                           ("val" if splits["val"] else "train (no val split)"),
                           "scenes": len(val)}
    step_mod = model
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [torch.device(dev).index] if str(dev).startswith("cuda") else None
        step_mod = DDP(_GenStep(model), device_ids=ids, find_unused_parameters=True)
    else:
        step_mod = _GenStep(model)
    writer = None
    if rank == 0:
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tb"))
        except ImportError:
            writer = None
    per_rank = -(-len(cache) // world)
    total_steps = cfg.epochs * math.ceil(per_rank / cfg.batch_size)
    for epoch in range(state["epoch"], cfg.epochs):
        model.train()
        order = rank_rows(epoch_order(described, cfg.seed, epoch, cfg.rebalance), rank, world)
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}  # per loss: the batches that gave it (gen / disc steps)
        bar = _bar(cfg, rank, len(order), epoch)
        for k in range(0, len(order), cfg.batch_size):
            batch = cache.batch(order[k: k + cfg.batch_size]).to(dev)
            frac = state["step"] / max(1, total_steps - 1)
            tau = cfg.tau_start + (cfg.tau_end - cfg.tau_start) * min(1.0, frac)
            model.set_gumbel_temperature(tau)
            if cfg.gan and (k // cfg.batch_size) % 2 == 1:
                loss = step_mod(batch, "disc")
                opt_d.zero_grad(set_to_none=True)
                loss.backward()
                opt_d.step()
                parts = {"disc": float(loss.detach())}
            else:
                losses = model.compute_losses(batch) if world == 1 else None
                total = losses.total if losses is not None else step_mod(batch, "gen")
                opt_g.zero_grad(set_to_none=True)
                total.backward()
                opt_g.step()
                parts = losses.items() if losses is not None else {"loss": float(total.detach())}
            for kk, vv in parts.items():
                sums[kk] = sums.get(kk, 0.0) + vv
                counts[kk] = counts.get(kk, 0) + 1
            state["step"] += 1
            if writer and state["step"] % cfg.log_every == 0:
                for kk, vv in parts.items():
                    writer.add_scalar(f"train/{kk}", vv, state["step"])
                writer.add_scalar("train/tau", tau, state["step"])
            if bar is not None:
                bar.update(len(batch.past))
                bar.set_postfix({kk: f"{vv:.3f}" for kk, vv in parts.items()})
        if bar is not None:
            bar.close()
        val_ade = validate(model, val, cfg, dev)
        rec = {"epoch": epoch + 1, **{kk: vv / counts[kk] for kk, vv in sums.items()},
               "val_min_ade_joint": val_ade}
        state["history"].append(rec)
        state["epoch"] = epoch + 1
        if writer:
            writer.add_scalar("val/min_ade_joint", val_ade, epoch + 1)
        if rank == 0:
            save_checkpoint(out, model, opt_g, opt_d, state)
            if cfg.progress:
                print(json.dumps(rec), file=sys.stderr)
    if writer:
        writer.close()
    if world > 1:
        import torch.distributed as dist

        # every rank must hold the same weights (DDP averaged the gradients)
        flat = torch.cat([p.detach().reshape(-1).double() for p in model.parameters()])
        lo, hi = flat.clone(), flat.clone()
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
        state["ddp"] = {"world_size": world, "params_in_sync": bool(torch.equal(lo, hi))}
        if rank == 0:
            tmpj = out / ".trainer_state.json.tmp"
            tmpj.write_text(json.dumps(state, indent=1))
            os.replace(tmpj, state_json)
        dist.barrier()
        dist.destroy_process_group()
    return state


def _has_language(ds: SceneDataset, cfg: TrainConfig) -> bool:
    return bool(cfg.captions) or "descriptions" in ds.columns


def _bar(cfg: TrainConfig, rank: int, n: int, epoch: int):
    if not cfg.progress or rank != 0:
        return None
    from tqdm import tqdm

    return tqdm(total=n, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="scene", file=sys.stderr,
                disable=not sys.stderr.isatty(), leave=False)


@torch.no_grad()
def validate(model, cache: ArrayCache, cfg: TrainConfig, device: str | None = None) -> float:
    """Joint min-of-N ADE on the validation split with a fixed noise seed (no RNG side effects)."""
    from .model import losses as L

    dev = device or cfg.device
    model.eval()
    g = torch.Generator(device=dev).manual_seed(cfg.seed + 1)
    tot = n = 0.0
    for k in range(0, len(cache), 64):
        b = cache.batch(list(range(k, min(len(cache), k + 64)))).to(dev)
        out = model(b, cfg.n_samples, generator=g)
        # the mean over scenes with a valid future (as min_ade_joint's, but over all batches)
        ade, count = L.joint_ade(out.trajectories, b.future, b.future_valid, b.agent_mask)
        ok = count > 0
        tot += float(ade.amin(dim=1)[ok].sum())
        n += int(ok.sum())
    model.train()
    return tot / max(n, 1)


#: in ``RUN/checkpoint/``: the epoch its weights end (checked against the trainer state)
EPOCH_FILE = "trainer_epoch.txt"


def _check_saved_epochs(out: Path, state: dict, ts: dict) -> None:
    """The three parts of a checkpoint are written one after the other; a run stopped in
    between holds parts of two epochs, and resuming it would train from a mix. Refuse it,
    naming each part's epoch (runs saved before the epochs were stamped pass)."""
    got = {"trainer_state.json": state.get("epoch"), "trainer_state.pt": ts.get("epoch")}
    f = out / "checkpoint" / EPOCH_FILE
    if f.exists():
        got[f"checkpoint/{EPOCH_FILE}"] = int(f.read_text().strip())
    known = {k: v for k, v in got.items() if v is not None}
    if len(set(known.values())) > 1:
        parts = ", ".join(f"{k} epoch {v}" for k, v in known.items())
        raise ValueError(f"{out}: the run stopped while saving a checkpoint ({parts}); "
                         "its parts disagree, so it cannot resume: train it again")


def save_checkpoint(out: Path, model, opt_g, opt_d, state: dict) -> None:
    from transformers.utils import logging as tl

    tl.disable_progress_bar()

    def write(d: Path) -> None:
        model.save_pretrained(d)
        (d / EPOCH_FILE).write_text(f"{state['epoch']}\n")

    _atomic_dir(out / "checkpoint", write)
    tmp = out / ".trainer_state.pt.tmp"
    rng = {"opt_g": opt_g.state_dict(), "opt_d": opt_d.state_dict(),
           "torch_rng": torch.get_rng_state(), "epoch": state["epoch"]}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        rng["cuda_rng"] = torch.cuda.get_rng_state_all()  # the noise of a CUDA run
    torch.save(rng, tmp)
    os.replace(tmp, out / "trainer_state.pt")
    tmpj = out / ".trainer_state.json.tmp"
    tmpj.write_text(json.dumps(state, indent=1))
    os.replace(tmpj, out / "trainer_state.json")


# ----------------------------------------------------------------------------- CLI
def config_from_args(a: argparse.Namespace) -> TrainConfig:
    over = dict(data=a.data, out=a.out, vocab=a.vocab, captions=a.captions, vocab_dir=a.vocab_dir,
                decoder=a.decoder, no_attention=a.no_attention or None,
                no_agent_attention=a.no_agent_attention or None, epochs=a.epochs, seed=a.seed,
                batch_size=a.batch_size, max_train_scenes=a.max_train_scenes,
                gan=False if a.no_gan else None, device=a.device,
                progress=False if a.no_progress else None,
                val_data=getattr(a, "val_data", None))
    if a.config:
        return TrainConfig.from_yaml(a.config, **over)
    return TrainConfig(**{k: v for k, v in over.items() if v is not None})


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point for ``python -m nlcap.train`` / ``torchrun -m nlcap.train``."""
    from .cli import _set_threads
    from .run_cli import add_train_args

    _set_threads(None)
    from .alloc import keep_freed_memory

    keep_freed_memory()  # as the nlcap command does (NLCAP_MALLOC=default: off)
    p = argparse.ArgumentParser(prog="nlcap.train", description="Train an nlcap model.")
    add_train_args(p)
    a = p.parse_args(argv)
    try:
        cfg = config_from_args(a)
        t = time.perf_counter()
        state = train(cfg, resume=a.resume)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        print(f"nlcap train: error: {e}", file=sys.stderr)
        return 1
    if int(os.environ.get("RANK", "0")) == 0:
        from .cli import dumps_json

        print(dumps_json({"epochs": state["epoch"], "seconds": round(time.perf_counter() - t, 1),
                          "last": state["history"][-1] if state["history"] else None}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
