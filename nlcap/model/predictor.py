"""The predictor: configuration + model in the Hugging Face ``PretrainedConfig`` /
``PreTrainedModel`` pattern, and the ``predict`` entry point on Scenes.

    from nlcap.model import NlcapConfig, NlcapModel
    from nlcap.vocab import SyntheticVocabulary
    vocab = SyntheticVocabulary()
    model = NlcapModel(NlcapConfig.for_vocabulary(vocab, variant="ours"), vocab=vocab)
    out = model(batch, n_samples=6)            # PredictorOutput, focal frame
    losses = model.compute_losses(batch)       # for the trainer
    model.save_pretrained("run/checkpoint")    # config.json + model.safetensors + vocab.json
    model = NlcapModel.from_pretrained("run/checkpoint")
    preds = model.predict(scenes, 6, descriptions=[{"veh1": ["TurnLeft"]}])

Variants (``lstm``, ``mha``, ``ours_no_attention``, ``ours_no_agent_attention``, ``ours``)
are settings of :class:`NlcapConfig` (see :mod:`nlcap.model.baselines`).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn
from transformers import PretrainedConfig, PreTrainedModel

from . import losses as L
from .baselines import DECODERS, VARIANTS, AgentMHAContext, NoContext, variant_name
from .decoder import LanguageContext, TokenEmbedding, TrajectoryDecoder
from .discriminator import TrajectoryDiscriminator
from .encoder import SceneEncoder, agent_to_focal, to_local
from .sentence import SentenceGenerator
from .sentence import description_mask as readable_tokens


class NlcapConfig(PretrainedConfig):
    """Every setting of the predictor (saved as ``config.json``).

    Sizes follow the paper (DESIGN.md): agent LSTM hidden 32 / output 32, map and
    interaction width 32, token embedding / token encoder 4 for the synthetic vocabulary
    and 16 for natural, attention MLP hidden 4, dropout 0.2, MHA
    baseline 6 heads x 10 dims. ``pretrained_embedding_dim`` > 0 gives a (frozen) table of
    that width (e.g. GloVe 50-d) followed by a linear map to ``embed_dim``.
    ``straight_through=False`` reproduces the official code (no gradient across the
    sampled tokens). ``sentence_feedback`` makes the sentence generator autoregressive (ours;
    False: the official code's same input at every slot, see
    :mod:`nlcap.model.sentence`). ``teacher_forcing`` is the probability, per described agent and
    training batch, that the decoder reads the reference description instead of a sample
    (0 as in the paper; but where the past cannot tell e.g. a left from a right turn,
    nothing else ties TurnLeft to the left rather than to the right, so a trainer should
    keep some: see tests/test_model.py). ``description_dropout`` is the probability, per agent
    and training batch, that the decoder reads the empty (all-``<pad>``) description: the
    empty description then means "no words known" and its samples cover every future the
    words could pick (0 in the paper, where the decoder never reads an empty description, so
    information gain compares against an input it never saw).

    Where nlcap departs from the paper (README): the sentence generator's LSTM is 32 wide
    for the synthetic vocabulary (the paper: 4) and reads the agent's current displacement
    beside ``h0``.

    Choices the paper leaves open (ours): decoder hidden 32, noise 8 per agent and sample;
    each agent sees its ``lanes_per_agent`` nearest lanes (VectorNet subgraph in its own
    frame, then self-attention); ``decoder_state_dim`` 0 feeds the decoder's state
    ``[x/10, y/10, dx, dy]`` straight into its LSTM (> 0: a ReLU layer of that width first).
    """

    model_type = "nlcap"

    def __init__(
        self,
        decoder: str = "ours",
        token_attention: bool = True,
        agent_attention: bool = True,
        # vocabulary
        vocab_kind: str = "synthetic",
        vocab_size: int = 20,
        pad_id: int = 0,
        bos_id: int = 1,
        eos_id: int = 2,
        agent_token_ids: Sequence[int] = (16, 17, 18, 19),
        max_tokens: int = 10,
        # batch layout
        max_agents: int = 4,
        past_steps: int = 20,
        future_steps: int = 30,
        dt: float | None = None,
        max_lanes: int = 32,
        lane_points: int = 10,
        lane_radius: float = 60.0,
        n_agent_types: int = 7,
        lane_attr_dim: int = 4,
        # sizes
        map_dim: int = 32,
        map_heads: int = 2,
        lanes_per_agent: int = 16,
        agent_hidden: int = 32,
        agent_out: int = 32,
        gnn_layers: int = 2,
        noise_dim: int = 8,
        sentence_hidden: int = 4,
        embed_dim: int = 4,
        token_hidden: int = 4,
        attention_hidden: int = 4,
        decoder_hidden: int = 32,
        decoder_state_dim: int = 0,
        mha_heads: int = 6,
        mha_head_dim: int = 10,
        discriminator_hidden: int = 32,
        dropout: float = 0.2,
        pretrained_embedding_dim: int = 0,
        freeze_pretrained_embedding: bool = True,
        # sampling and training
        straight_through: bool = True,
        sentence_feedback: bool = True,
        gumbel_temperature: float = 1.0,
        n_samples: int = 6,
        teacher_forcing: float = 0.0,
        description_dropout: float = 0.0,
        ade_weight: float = 1.0,
        caption_weight: float = 1.0,
        gan_weight: float = 1.0,
        **kwargs: Any,
    ):
        self.decoder = decoder
        self.token_attention = bool(token_attention)
        self.agent_attention = bool(agent_attention)
        self.vocab_kind = vocab_kind
        self.vocab_size = int(vocab_size)
        self.pad_id, self.bos_id, self.eos_id = int(pad_id), int(bos_id), int(eos_id)
        self.agent_token_ids = [int(i) for i in agent_token_ids]
        self.max_tokens = int(max_tokens)
        self.max_agents = int(max_agents)
        self.past_steps, self.future_steps = int(past_steps), int(future_steps)
        # seconds per step of the training data (None: not recorded, checkpoints before it)
        self.dt = None if dt is None else float(dt)
        self.max_lanes, self.lane_points = int(max_lanes), int(lane_points)
        self.lane_radius = float(lane_radius)
        self.n_agent_types, self.lane_attr_dim = int(n_agent_types), int(lane_attr_dim)
        self.map_dim, self.map_heads = int(map_dim), int(map_heads)
        self.lanes_per_agent = int(lanes_per_agent)
        self.agent_hidden, self.agent_out = int(agent_hidden), int(agent_out)
        self.gnn_layers, self.noise_dim = int(gnn_layers), int(noise_dim)
        self.sentence_hidden, self.embed_dim = int(sentence_hidden), int(embed_dim)
        self.token_hidden, self.attention_hidden = int(token_hidden), int(attention_hidden)
        self.decoder_hidden, self.decoder_state_dim = int(decoder_hidden), int(decoder_state_dim)
        self.mha_heads, self.mha_head_dim = int(mha_heads), int(mha_head_dim)
        self.discriminator_hidden = int(discriminator_hidden)
        self.dropout = float(dropout)
        self.pretrained_embedding_dim = int(pretrained_embedding_dim)
        self.freeze_pretrained_embedding = bool(freeze_pretrained_embedding)
        self.straight_through = bool(straight_through)
        self.sentence_feedback = bool(sentence_feedback)
        self.gumbel_temperature = float(gumbel_temperature)
        self.n_samples = int(n_samples)
        self.teacher_forcing = float(teacher_forcing)
        self.description_dropout = float(description_dropout)
        self.ade_weight, self.caption_weight = float(ade_weight), float(caption_weight)
        self.gan_weight = float(gan_weight)
        super().__init__(**kwargs)
        self.validate_settings()

    def validate_settings(self) -> None:
        """Raise ValueError naming the setting that makes no sense."""
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder {self.decoder!r} not in {DECODERS}")
        if self.decoder != "ours" and (self.token_attention or self.agent_attention):
            raise ValueError(f"decoder {self.decoder!r} reads no language: token_attention and "
                             "agent_attention must be False")
        positive = ("vocab_size", "max_tokens", "max_agents", "future_steps", "lane_points",
                    "map_dim", "agent_hidden", "agent_out", "noise_dim", "sentence_hidden",
                    "embed_dim", "token_hidden", "attention_hidden", "decoder_hidden",
                    "mha_heads", "mha_head_dim", "discriminator_hidden",
                    "n_samples", "map_heads", "lanes_per_agent")
        for k in positive:
            if getattr(self, k) <= 0:
                raise ValueError(f"{k} must be positive, got {getattr(self, k)}")
        if self.decoder_state_dim < 0:
            raise ValueError(f"decoder_state_dim must be >= 0, got {self.decoder_state_dim}")
        if self.map_dim % self.map_heads:
            raise ValueError(f"map_dim {self.map_dim} is not divisible by map_heads {self.map_heads}")
        if self.max_tokens < 2:
            raise ValueError(f"max_tokens must be >= 2 (<bos> and <eos>), got {self.max_tokens}")
        ids = [self.pad_id, self.bos_id, self.eos_id] + list(self.agent_token_ids)
        bad = [i for i in ids if not 0 <= i < self.vocab_size]
        if bad:
            raise ValueError(f"token ids {bad} outside the vocabulary 0..{self.vocab_size - 1}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 0.0 <= self.teacher_forcing <= 1.0:
            raise ValueError(f"teacher_forcing must be in [0, 1], got {self.teacher_forcing}")
        # the sum, with a rounding margin: 0.9 + 0.1 is a valid split of the draws although
        # 1 - 0.9 < 0.1 in binary floating point
        if not (0.0 <= self.description_dropout
                and self.teacher_forcing + self.description_dropout <= 1.0 + 1e-9):
            raise ValueError(f"description_dropout must be in [0, 1 - teacher_forcing], got "
                             f"{self.description_dropout} with teacher_forcing "
                             f"{self.teacher_forcing}")
        if self.gumbel_temperature <= 0:
            raise ValueError(f"gumbel_temperature must be positive, got {self.gumbel_temperature}")

    @property
    def variant(self) -> str:
        return variant_name(self.decoder, self.token_attention, self.agent_attention)

    @property
    def uses_language(self) -> bool:
        return self.decoder == "ours"

    @classmethod
    def for_vocabulary(cls, vocab, variant: str = "ours", **overrides: Any) -> "NlcapConfig":
        """The paper's settings for ``vocab`` (anything with the Vocabulary interface) and a
        named variant; token embedding and token encoder 4 wide for synthetic, 16 for a
        natural vocabulary (the paper's sizes); the sentence generator's LSTM 32 for synthetic
        (the paper: 4, which on the embedded default learns only the marginal distribution of
        words, whatever the agent; README, "Where nlcap departs from the paper"), 16 for
        natural."""
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}; choose from {sorted(VARIANTS)}")
        kind = getattr(vocab, "kind", "base")
        size = 16 if kind == "natural" else 4
        gen_hidden = 16 if kind == "natural" else 32
        kw: dict[str, Any] = dict(VARIANTS[variant])
        kw.update(vocab_kind=kind, vocab_size=vocab.size, pad_id=vocab.pad_id,
                  bos_id=vocab.bos_id, eos_id=vocab.eos_id,
                  agent_token_ids=list(vocab.agent_token_ids),
                  sentence_hidden=gen_hidden, embed_dim=size, token_hidden=size)
        kw.update(overrides)
        return cls(**kw)

    def batch_config(self):
        from ..data import BatchConfig

        return BatchConfig(max_agents=self.max_agents, max_lanes=self.max_lanes,
                           lane_points=self.lane_points, lane_radius=self.lane_radius)


@dataclass
class PredictorOutput:
    """What :meth:`NlcapModel.forward` returns. B scenes, A slots, N samples, T future
    steps, M token slots, V vocabulary. Language fields are None for ``lstm`` / ``mha``.

    trajectories [B, A, N, T, 2]   focal frame of the batch (zero in padded slots)
    trajectories_local [B, A, N, T, 2]   each agent's own frame at t = 0
    token_ids [B, A, N, M]         the description each sample was decoded from (sampled,
                                   or the given one); positions the decoder does not read
                                   (after the first <eos>, padded slots) are <pad>
    token_logits [B, A, N, M, V]   the sentence generator's logits (for the caption loss)
    token_attention [B, A, N, T, M]   Luong weights per future step (zero on masked tokens;
                                   with token attention off: one-hot on the token read)
    agent_attention [B, A, N, M, A]   agent-attention weights of agent tokens over slots
                                   (zero rows for other tokens and padded slots; None when
                                   the variant has no agent attention or no token names one)
    agent_origin [B, A, 2], agent_yaw [B, A]   the agents' frames in the focal frame
    """

    trajectories: torch.Tensor
    trajectories_local: torch.Tensor
    agent_origin: torch.Tensor
    agent_yaw: torch.Tensor
    token_ids: torch.Tensor | None = None
    token_logits: torch.Tensor | None = None
    token_attention: torch.Tensor | None = None
    agent_attention: torch.Tensor | None = None


@dataclass
class LossOutput:
    """``total`` is the weighted sum the trainer backpropagates; the parts are for logs."""

    total: torch.Tensor
    ade: torch.Tensor
    caption: torch.Tensor
    gan: torch.Tensor
    output: PredictorOutput

    def items(self) -> dict[str, float]:
        f = lambda x: float(x.detach())  # noqa: E731
        return {"loss": f(self.total), "ade": f(self.ade), "caption": f(self.caption),
                "gan": f(self.gan)}


@dataclass
class ScenePrediction:
    """Predictions for one scene, world frame. A' = the scene's selected agents (slot order,
    see :func:`nlcap.data.select_agents`), N samples, T steps, M tokens.

    trajectories [A', N, T, 2] float64 world metres; sentences[a][n] is a list of words
    (None for ``lstm`` / ``mha``); token_ids [A', N, M]; token_attention [A', N, T, M];
    agent_attention [A', N, M, A] or None.
    """

    scenario_id: str
    agent_index: list[int]
    track_ids: list[str]
    trajectories: np.ndarray
    sentences: list[list[list[str]]] | None
    token_ids: np.ndarray | None
    token_attention: np.ndarray | None
    agent_attention: np.ndarray | None
    fixed: list[bool]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (lists of floats)."""
        arr = lambda x: None if x is None else np.asarray(x).tolist()  # noqa: E731
        return {"scenario_id": self.scenario_id, "agent_index": self.agent_index,
                "track_ids": self.track_ids, "trajectories": arr(self.trajectories),
                "sentences": self.sentences, "token_ids": arr(self.token_ids),
                "token_attention": arr(self.token_attention),
                "agent_attention": arr(self.agent_attention), "fixed": self.fixed}


class _quiet_hf:
    """Silence transformers' progress bars around a save or a load (restored after)."""

    def __enter__(self):
        from transformers.utils import logging as hf_logging

        self._log = hf_logging
        self._was = hf_logging.is_progress_bar_enabled()
        hf_logging.disable_progress_bar()

    def __exit__(self, *exc):
        if self._was:
            self._log.enable_progress_bar()
        return False


def _ensure_vocab_kind(kind: str | None) -> None:
    """Import the module that registers a vocabulary kind (e.g. ``natural``) if present."""
    from ..vocab.base import VOCAB_KINDS

    if kind and kind not in VOCAB_KINDS:
        name = f"nlcap.vocab.{kind}"
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name)


class NlcapModel(PreTrainedModel):
    """Encoder -> (sentence generator ->) decoder, plus the GAN discriminator.

    ``vocab``: the Vocabulary the token ids refer to (saved beside the weights).
    ``pretrained_embeddings``: optional ``[V, pretrained_embedding_dim]`` matrix copied into
    the token table at construction (e.g. GloVe vectors for a natural vocabulary).
    """

    config_class = NlcapConfig
    base_model_prefix = "nlcap"
    main_input_name = "batch"
    #: skip the free-running sample for agents whose description is fixed when the logits
    #: are the teacher-forced ones anyway (training with teacher forcing; exact: each row
    #: keeps its Gumbel noise). False: sample every row (the plain computation, for tests)
    skip_fixed_sampling: bool = True

    def __init__(self, config: NlcapConfig, vocab=None, pretrained_embeddings=None):
        super().__init__(config)
        c = config
        self.encoder = SceneEncoder(c.map_dim, c.agent_hidden, c.agent_out, c.n_agent_types,
                                    c.lane_attr_dim, c.gnn_layers, c.map_heads,
                                    c.lanes_per_agent)
        if c.decoder == "ours":
            from ..vocab.base import Vocabulary

            forbid = (Vocabulary.unk_id,) if c.vocab_kind == "synthetic" else ()
            self.sentence = SentenceGenerator(c.agent_out + 2, c.sentence_hidden, c.noise_dim,
                                              c.vocab_size, c.max_tokens, c.dropout,
                                              bos_id=c.bos_id, pad_id=c.pad_id, forbid=forbid,
                                              feedback=c.sentence_feedback)
            self.token_embedding = TokenEmbedding(c.vocab_size, c.embed_dim, c.pad_id,
                                                  c.pretrained_embedding_dim,
                                                  c.freeze_pretrained_embedding)
            context: nn.Module = LanguageContext(
                c.embed_dim, c.token_hidden, c.decoder_hidden, c.max_agents, c.attention_hidden,
                c.dropout, c.token_attention, c.agent_attention)
        elif c.decoder == "mha":
            context = AgentMHAContext(c.decoder_hidden, c.mha_heads, c.mha_head_dim)
        else:
            context = NoContext()
        self.decoder = TrajectoryDecoder(c.agent_out, c.noise_dim, c.decoder_hidden,
                                         c.future_steps, context, c.decoder_state_dim)
        self.discriminator = TrajectoryDiscriminator(c.discriminator_hidden)
        self.gumbel_temperature = c.gumbel_temperature
        self.vocab = None
        if vocab is not None:
            self.set_vocabulary(vocab)
        self.post_init()
        if pretrained_embeddings is not None:
            if c.decoder != "ours" or not c.pretrained_embedding_dim:
                raise ValueError("pretrained_embeddings given but the configuration has no "
                                 "pretrained table (set pretrained_embedding_dim and decoder='ours')")
            self.token_embedding.load_pretrained(pretrained_embeddings)

    @classmethod
    def for_vocabulary(cls, vocab, variant: str = "ours", embeddings=None,
                       **overrides: Any) -> "NlcapModel":
        """A fresh model with the paper's settings for ``vocab`` and ``variant``.

        ``embeddings``: optional ``[V, D]`` pretrained word vectors (array, tensor or
        :class:`nlcap.vocab.embeddings.EmbeddingMatrix`) for the token table; D becomes
        ``pretrained_embedding_dim`` (frozen unless ``freeze_pretrained_embedding=False``).
        """
        if embeddings is not None:
            mat = getattr(embeddings, "matrix", embeddings)
            overrides.setdefault("pretrained_embedding_dim", int(np.shape(mat)[1]))
        cfg = NlcapConfig.for_vocabulary(vocab, variant, **overrides)
        return cls(cfg, vocab=vocab, pretrained_embeddings=embeddings)

    # ------------------------------------------------------------------ HF plumbing
    def _init_weights(self, module: nn.Module) -> None:
        """Keep PyTorch's default initialisation (the modules set their own)."""

    def set_vocabulary(self, vocab) -> None:
        """Attach ``vocab`` after checking that it matches the configuration."""
        c = self.config
        got = (vocab.size, vocab.pad_id, vocab.bos_id, vocab.eos_id, list(vocab.agent_token_ids))
        want = (c.vocab_size, c.pad_id, c.bos_id, c.eos_id, list(c.agent_token_ids))
        if c.uses_language and got != want:
            raise ValueError(f"vocabulary (size, pad, bos, eos, agent ids) {got} does not match "
                             f"the model configuration {want}")
        self.vocab = vocab

    def set_gumbel_temperature(self, tau: float) -> None:
        """The trainer's annealing hook."""
        if not tau > 0:
            raise ValueError(f"Gumbel-softmax temperature must be positive, got {tau}")
        self.gumbel_temperature = float(tau)

    def save_pretrained(self, save_directory: str | os.PathLike, *args: Any, **kwargs: Any):
        """``config.json`` + ``model.safetensors`` (+ the vocabulary's files) in the folder."""
        with _quiet_hf():
            out = super().save_pretrained(save_directory, *args, **kwargs)
        if self.vocab is not None and kwargs.get("is_main_process", True):
            self.vocab.save(save_directory)
        return out

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | os.PathLike, *args: Any,
                        **kwargs: Any) -> "NlcapModel":
        """Rebuild the model and its vocabulary from a folder that :meth:`save_pretrained`
        wrote. Weights come from safetensors only (no pickled code is ever loaded)."""
        from ..vocab.base import load_vocabulary

        path = Path(pretrained_model_name_or_path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"{path}: no config.json here (not a saved nlcap model)")
        if not (path / "model.safetensors").is_file():
            raise FileNotFoundError(f"{path}: no model.safetensors here")
        kwargs.setdefault("use_safetensors", True)
        want_info = bool(kwargs.pop("output_loading_info", False))
        with _quiet_hf():
            model, info = super().from_pretrained(str(path), *args, output_loading_info=True,
                                                  **kwargs)
        # a tensor the file lacks would keep uninitialised memory (_init_weights leaves
        # modules alone), and transformers only logs it: refuse, naming the keys
        problems = {k: sorted(str(x) for x in info.get(k) or ())
                    for k in ("missing_keys", "unexpected_keys", "mismatched_keys")}
        if any(problems.values()):
            said = "; ".join(f"{k.replace('_', ' ')}: {', '.join(v[:8])}"
                             + (f" (+{len(v) - 8} more)" if len(v) > 8 else "")
                             for k, v in problems.items() if v)
            raise ValueError(f"{path / 'model.safetensors'} does not match the model that "
                             f"config.json describes ({said}); was it saved by another "
                             "version of nlcap?")
        if (path / "vocab.json").is_file():
            import json

            _ensure_vocab_kind(json.loads((path / "vocab.json").read_text()).get("kind"))
            model.set_vocabulary(load_vocabulary(path))
        elif model.config.uses_language:
            raise FileNotFoundError(f"{path}: no vocab.json beside the weights; the language "
                                    "model cannot turn its token ids into words without it")
        model.gumbel_temperature = model.config.gumbel_temperature
        c = model.config
        if c.uses_language and c.pretrained_embedding_dim and c.freeze_pretrained_embedding:
            model.token_embedding.embed.weight.requires_grad_(False)  # loading resets it
        return (model, info) if want_info else model

    def generator_parameters(self) -> list[nn.Parameter]:
        """Everything the generator's optimiser updates (all but the discriminator)."""
        skip = {id(p) for p in self.discriminator.parameters()}
        return [p for p in self.parameters() if p.requires_grad and id(p) not in skip]

    def discriminator_parameters(self) -> list[nn.Parameter]:
        return list(self.discriminator.parameters())

    def count_parameters(self, trainable_only: bool = True) -> dict[str, int]:
        """Parameter counts: ``predictor`` (what predicts: all but the discriminator),
        ``discriminator`` and ``total``."""
        def n(ps):
            return sum(p.numel() for p in ps if p.requires_grad or not trainable_only)
        d = n(self.discriminator.parameters())
        t = n(self.parameters())
        return {"predictor": t - d, "discriminator": d, "total": t}

    # ------------------------------------------------------------------ forward
    def _fixed_tokens(self, tokens: torch.Tensor, b: int, a: int) -> torch.Tensor:
        m = self.config.max_tokens
        tokens = torch.as_tensor(tokens, dtype=torch.long, device=self.device)
        if tokens.dim() != 3 or tokens.shape[:2] != (b, a):
            raise ValueError(f"descriptions must be [B={b}, A={a}, M] token ids, got "
                             f"{tuple(tokens.shape)}")
        if tokens.shape[2] > m:
            extra = tokens[..., m:]
            if bool((extra != self.config.pad_id).any()):
                raise ValueError(f"descriptions have {tokens.shape[2]} token slots with content "
                                 f"beyond the model's max_tokens={m}")
            tokens = tokens[..., :m]
        if tokens.shape[2] < m:
            pad = tokens.new_full((b, a, m - tokens.shape[2]), self.config.pad_id)
            tokens = torch.cat([tokens, pad], dim=-1)
        if bool((tokens < 0).any()) or bool((tokens >= self.config.vocab_size).any()):
            raise ValueError(f"description token ids outside 0..{self.config.vocab_size - 1}")
        return tokens

    def forward(self, batch, n_samples: int | None = None, *,
                descriptions: torch.Tensor | None = None,
                description_mask: torch.Tensor | None = None,
                generator: torch.Generator | None = None, greedy: bool = False,
                reference_tokens: torch.Tensor | None = None,
                noise_scale: float = 1.0) -> PredictorOutput:
        """Predict ``n_samples`` joint futures for every scene of ``batch``.

        ``descriptions [B, A, M']``: token ids the decoder conditions on instead of sampling
        (the "edit the words" path), for the agents where ``description_mask [B, A]`` is
        True (default: all). An all-``<pad>`` row conditions on the empty description.
        ``generator`` makes the noise reproducible; ``greedy`` takes the most likely sentence
        (argmax with no Gumbel noise, the generator's noise input at its mean of zero) instead
        of sampling one. ``reference_tokens [B, A, M']``: the reference descriptions; with an
        autoregressive generator, ``token_logits`` are then its teacher-forced logits (each
        slot reads the reference's previous token), as the caption loss needs.
        ``noise_scale`` multiplies the latent noise (sentence generator and decoder alike; the
        draw itself is unchanged, so the random stream is the same): 1 is the trained model,
        0 its deterministic mean, values between trace how sample spread trades against
        coverage (``bench/entropy_frontier.py``). The Gumbel noise of sampled words is kept.
        """
        c = self.config
        n = int(c.n_samples if n_samples is None else n_samples)
        if n <= 0:
            raise ValueError(f"n_samples must be positive, got {n}")
        if not (float(noise_scale) >= 0.0 and np.isfinite(noise_scale)):
            raise ValueError(f"noise_scale must be a finite number >= 0, got {noise_scale!r}")
        agent_mask = batch.agent_mask.bool()
        b, a = agent_mask.shape
        if a > c.max_agents:
            raise ValueError(f"batch has {a} agent slots, the model was built for {c.max_agents}")
        enc = self.encoder(batch)
        dev = enc["h0"].device
        z = torch.randn((b, n, a, c.noise_dim), generator=generator, dtype=torch.float32,
                        device=dev)
        if noise_scale != 1.0:
            z = z * float(noise_scale)
        h0 = enc["h0"].unsqueeze(1).expand(b, n, a, enc["h0"].shape[-1])
        g = b * n
        gmask = agent_mask.unsqueeze(1).expand(b, n, a).reshape(g, a)
        ids = logits = att = agt = None
        ctx_state = None
        if c.uses_language:
            if descriptions is None and description_mask is not None:
                raise ValueError("description_mask given without descriptions")
            m = c.max_tokens
            # greedy: the most likely sentence, at the noise's mean (shared by all samples;
            # the decoder still draws its own noise per sample)
            zs = torch.zeros_like(z) if greedy else z
            # the generator reads h0 and the current displacement (the decoder's v0)
            disp = enc["last_disp"].unsqueeze(1).expand(b, n, a, 2)
            h0f = torch.cat([h0, disp.to(h0.dtype)], dim=-1).reshape(b * n * a, -1)
            zf = zs.reshape(-1, c.noise_dim)
            # an Agent#k whose slot the scene lacks (padding) is never said: there is no agent
            # to attend to (the same rows in sampling and in the teacher-forced logits)
            cols = torch.tensor(c.agent_token_ids, dtype=torch.long, device=dev)
            k_in = min(len(cols), a)
            present = torch.zeros(b, len(cols), dtype=torch.bool, device=dev)
            present[:, :k_in] = agent_mask[:, :k_in]
            forbid_rows = (~present)[:, None, None, :].expand(b, n, a, len(cols)) \
                .reshape(b * n * a, len(cols))
            fixed = fm = None
            if descriptions is not None:
                fixed = self._fixed_tokens(descriptions, b, a)
                fmask = torch.ones(b, a, dtype=torch.bool, device=dev) if description_mask is None \
                    else torch.as_tensor(description_mask, device=dev).bool()
                if fmask.shape != (b, a):
                    raise ValueError(f"description_mask must be [B={b}, A={a}], got "
                                     f"{tuple(fmask.shape)}")
                fm = fmask[:, None, :, None].expand(b, n, a, m)
            teacher_logits = reference_tokens is not None and c.sentence_feedback
            if fixed is not None and teacher_logits and self.skip_fixed_sampling:
                # only the rows without a fixed description need a sampled sentence: the
                # others read theirs, and every row's logits are the teacher-forced ones
                r_all = b * n * a
                rows = (~fm[..., 0]).reshape(-1).nonzero().squeeze(1)
                _, ids_s, hot_s = self.sentence.sample(
                    h0f[rows], zf[rows], self.gumbel_temperature, hard_grad=c.straight_through,
                    generator=generator, greedy=greedy, noise_rows=(r_all, rows),
                    forbid=(cols, forbid_rows[rows]))
                ids = fixed.unsqueeze(1).expand(b, n, a, m).reshape(r_all, m)
                ids = ids.index_copy(0, rows, ids_s).reshape(b, n, a, m)
                emb_s = self.token_embedding(ids=ids_s) if hot_s is None else \
                    self.token_embedding(onehot=hot_s)
                emb = self.token_embedding(ids=fixed).unsqueeze(1).expand(
                    b, n, a, m, emb_s.shape[-1]).reshape(r_all, m, -1).to(emb_s.dtype)
                emb = emb.index_copy(0, rows, emb_s).reshape(b, n, a, m, -1)
            else:
                logits, ids, onehot = self.sentence.sample(
                    h0f, zf, self.gumbel_temperature, hard_grad=c.straight_through,
                    generator=generator, greedy=greedy, forbid=(cols, forbid_rows))
                ids = ids.reshape(b, n, a, m)
                onehot = None if onehot is None else onehot.reshape(b, n, a, m, c.vocab_size)
                emb = self.token_embedding(ids=ids) if onehot is None else \
                    self.token_embedding(onehot=onehot)
                if fixed is not None:
                    ids = torch.where(fm, fixed.unsqueeze(1).expand(b, n, a, m), ids)
                    emb = torch.where(fm.unsqueeze(-1), self.token_embedding(ids=fixed).unsqueeze(1)
                                      .to(emb.dtype), emb)
            if teacher_logits:
                ref = self._fixed_tokens(reference_tokens, b, a).unsqueeze(1).expand(b, n, a, m)
                logits = self.sentence(h0f, zf, reference=ref.reshape(-1, m),
                                       forbid=(cols, forbid_rows))
            logits = logits.reshape(b, n, a, m, c.vocab_size)
            tmask = readable_tokens(ids, c.pad_id, c.eos_id) & agent_mask[:, None, :, None]
            agent_ids = torch.tensor(c.agent_token_ids, dtype=ids.dtype, device=dev)
            is_agent = torch.isin(ids, agent_ids)
            ctx_state = self.decoder.context.start(
                emb.reshape(g, a, m, -1), tmask.reshape(g, a, m), is_agent.reshape(g, a, m), gmask)
            ids = torch.where(tmask, ids, torch.full_like(ids, c.pad_id))
        v0 = enc["last_disp"].unsqueeze(1).expand(b, n, a, 2).reshape(g, a, 2)
        traj, weights = self.decoder(h0.reshape(g, a, -1), z.reshape(g, a, -1), v0, gmask,
                                     ctx_state)
        am = agent_mask.to(traj.dtype)[:, :, None, None, None]
        local = traj.reshape(b, n, a, c.future_steps, 2).transpose(1, 2) * am  # [B, A, N, T, 2]
        focal = agent_to_focal(local, enc["origin"], enc["yaw"]) * am
        if c.uses_language:
            ctxm = self.decoder.context
            w = torch.stack(weights, dim=2)  # [G, A, T, M] compacted
            att = ctxm.uncompact(ctx_state, w, dim=3).reshape(b, n, a, c.future_steps, m)
            att = att.transpose(1, 2)
            if ctx_state["w_agent"] is not None:
                agt = ctxm.uncompact(ctx_state, ctx_state["w_agent"], dim=2)
                agt = agt.reshape(b, n, a, m, a).transpose(1, 2)
            elif c.agent_attention:  # no token names an agent: all-zero weights
                agt = att.new_zeros((b, a, n, m, a))
            ids = ids.transpose(1, 2)
            logits = logits.transpose(1, 2)
        return PredictorOutput(trajectories=focal, trajectories_local=local,
                               agent_origin=enc["origin"], agent_yaw=enc["yaw"],
                               token_ids=ids, token_logits=logits, token_attention=att,
                               agent_attention=agt)

    # ------------------------------------------------------------------ losses
    def check_time_base(self, n_past: int, dt: float, where: str) -> None:
        """Refuse data of another time base than the model was trained on: another number of
        past steps, or (where the config records it) another step length. A model for 20
        steps at 0.1 s run on ETH/UCY's 8 at 0.4 s would predict on the wrong clock.
        Only a config that records ``dt`` (the trainer's, since 2026-12-21) is checked: a
        hand-built one's ``past_steps`` is the default, whatever its data."""
        c = self.config
        if c.dt is None:
            return
        if int(n_past) != c.past_steps:
            raise ValueError(f"{where}: {n_past} past steps, the model was trained on "
                             f"{c.past_steps}")
        if abs(float(dt) - c.dt) > 1e-6 * max(c.dt, 1e-9):
            raise ValueError(f"{where}: {float(dt):g} s per step, the model was trained on "
                             f"{c.dt:g} s")

    def _check_future(self, batch) -> None:
        t = batch.future.shape[2]
        if t != self.config.future_steps:
            raise ValueError(f"batch has {t} future steps, the model predicts "
                             f"{self.config.future_steps}")

    def _disc_inputs(self, batch, output: PredictorOutput):
        """Discriminator inputs in agent frames: past ``[R, Tp, 2]``, its mask, the real
        future ``[R, 1, Tf, 2]``, the N predicted ones ``[R, N, Tf, 2]``, the real future's
        mask ``[R, Tf]`` (used for both) and the agents that count ``[R]`` (R = B * A)."""
        agent_mask = batch.agent_mask.bool()
        b, a = agent_mask.shape
        origin, yaw = output.agent_origin, output.agent_yaw
        pv = batch.past_valid.bool() & agent_mask.unsqueeze(-1)
        fv = batch.future_valid.bool() & agent_mask.unsqueeze(-1)
        past = to_local(batch.past, origin, yaw) * pv.unsqueeze(-1).to(batch.past.dtype)
        fut = to_local(batch.future, origin, yaw) * fv.unsqueeze(-1).to(batch.future.dtype)
        tp, tf = past.shape[2], fut.shape[2]
        n = output.trajectories_local.shape[2]
        fake = output.trajectories_local.reshape(b * a, n, tf, 2)
        count = agent_mask.reshape(-1) & fv.reshape(b * a, tf).any(-1)
        return (past.reshape(b * a, tp, 2), pv.reshape(b * a, tp), fut.reshape(b * a, 1, tf, 2),
                fake, fv.reshape(b * a, tf), count)

    def compute_losses(self, batch, n_samples: int | None = None, *,
                       generator: torch.Generator | None = None, with_gan: bool = True
                       ) -> LossOutput:
        """The generator's losses for one batch: min-of-N joint ADE + caption cross-entropy
        (agents with a description) + the GAN generator BCE, weighted by the config.

        The discriminator's parameters get no gradient from this loss (it is computed with
        them frozen); optimise :meth:`generator_parameters` with it.
        """
        c = self.config
        self._check_future(batch)
        n = int(c.n_samples if n_samples is None else n_samples)
        if n <= 0:
            raise ValueError(f"n_samples must be positive, got {n}")
        desc = dmask = None
        tokens = getattr(batch, "tokens", None)
        if c.uses_language and self.training and (c.teacher_forcing > 0 and tokens is not None
                                                  or c.description_dropout > 0):
            b, a = batch.agent_mask.shape
            dev = batch.agent_mask.device
            draw = torch.rand((b, a), generator=generator, device=dev)
            tf = draw < c.teacher_forcing
            if tokens is not None:
                tf = tf & batch.has_tokens.bool()
                desc = torch.where(tf.unsqueeze(-1), torch.as_tensor(tokens, device=dev),
                                   torch.full_like(torch.as_tensor(tokens, device=dev), c.pad_id))
            else:  # no references: nothing to teacher-force, only the dropout's empty words
                tf = torch.zeros_like(tf)
                desc = torch.full((b, a, c.max_tokens), c.pad_id, dtype=torch.long, device=dev)
            drop = (draw >= c.teacher_forcing) & (draw < c.teacher_forcing + c.description_dropout)
            dmask = tf | drop
        lang_ref = tokens if c.uses_language and tokens is not None else None
        out = self(batch, n, descriptions=desc, description_mask=dmask, generator=generator,
                   reference_tokens=lang_ref)
        ade = L.min_ade_joint(out.trajectories, batch.future, batch.future_valid, batch.agent_mask)
        zero = ade * 0.0
        cap = zero
        if c.uses_language and tokens is not None:
            toks = self._fixed_tokens(tokens, *batch.agent_mask.shape)
            cap = L.caption_cross_entropy(out.token_logits, toks, batch.has_tokens, c.pad_id)
        gan = zero
        if with_gan and c.gan_weight:
            past, pv, _, fake, fv, count = self._disc_inputs(batch, out)
            dparams = [p for p in self.discriminator.parameters() if p.requires_grad]
            for p in dparams:  # the generator's loss leaves the discriminator's grads alone
                p.requires_grad_(False)
            try:
                logits = self.discriminator(past, pv, fake, fv)  # [R, N]
            finally:
                for p in dparams:
                    p.requires_grad_(True)
            gan = L.generator_bce(logits, count.unsqueeze(-1).expand_as(logits))
        total = c.ade_weight * ade + c.caption_weight * cap + c.gan_weight * gan
        return LossOutput(total=total, ade=ade, caption=cap, gan=gan, output=out)

    def discriminator_loss(self, batch, output: PredictorOutput | None = None,
                           n_samples: int | None = None, *,
                           generator: torch.Generator | None = None) -> torch.Tensor:
        """BCE of the discriminator on the batch's real futures vs predicted ones (taken
        from ``output`` if given, else predicted here without gradient)."""
        self._check_future(batch)
        if output is None:
            with torch.no_grad():
                output = self(batch, n_samples, generator=generator)
        past, pv, real, fake, fv, count = self._disc_inputs(batch, output)
        past, real, fake = past.detach(), real.detach(), fake.detach()
        # one pass: the real future beside the N predicted ones
        logits = self.discriminator(past, pv, torch.cat([real, fake], dim=1), fv)  # [R, 1+N]
        mask = count.unsqueeze(-1).expand_as(logits)
        return L.discriminator_bce(logits[:, :1], logits[:, 1:], mask[:, :1], mask[:, 1:])

    # ------------------------------------------------------------------ predict
    def encode_descriptions(self, scenes: Sequence, descriptions: Sequence | None
                            ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Per-scene descriptions -> (ids ``[B, A, M]``, mask ``[B, A]``) in slot order.

        ``descriptions[i]`` for scene i is None (sample for every agent), a sequence in slot
        order (see :func:`nlcap.data.select_agents`) whose entries are None (sample), a
        string or a list of words, or a mapping from track id to a string or words. Words
        are checked against the vocabulary (unknown words, and the special tokens, are an
        error, not ``<unk>``). An empty string or list is the empty description, the all-
        ``<pad>`` row that ``description_dropout`` trains and information gain compares
        with ("no words known"). A string for a natural vocabulary goes through its
        tokenizer, with "agent K" meaning the scene's K-th agent (its track order), as in
        imported captions; ``Agent#k`` is always slot k - 1.
        """
        from ..data import select_agents

        if descriptions is None:
            return None
        c = self.config
        if not c.uses_language:
            raise ValueError(f"variant {c.variant!r} reads no descriptions")
        if self.vocab is None:
            raise ValueError("the model has no vocabulary attached (set_vocabulary)")
        if len(descriptions) != len(scenes):
            raise ValueError(f"{len(descriptions)} descriptions for {len(scenes)} scenes")
        b, a, m = len(scenes), c.max_agents, c.max_tokens
        ids = torch.full((b, a, m), c.pad_id, dtype=torch.long)
        mask = torch.zeros((b, a), dtype=torch.bool)
        for i, (scene, d) in enumerate(zip(scenes, descriptions)):
            if d is None:
                continue
            sel = select_agents(scene, a)
            agent_slots = [-1] * scene.n_agents  # scene agent -> slot, as captions import
            for slot, agent in enumerate(sel):
                agent_slots[agent] = slot
            if isinstance(d, Mapping):
                tracks = [scene.track_ids[k] for k in sel]
                d = {str(k): v for k, v in d.items()}  # Scene keeps track ids as str
                unknown = sorted(set(d) - set(tracks))
                if unknown:
                    raise ValueError(f"scene {scene.scenario_id!r}: descriptions for track ids "
                                     f"{unknown} that are not among the selected agents {tracks}")
                slots = [d.get(t) for t in tracks]
            else:
                if isinstance(d, str):
                    raise ValueError(f"scene {scene.scenario_id!r}: give a list per agent slot "
                                     "or a mapping from track id, not one string")
                slots = list(d)
                if len(slots) > len(sel):
                    raise ValueError(f"scene {scene.scenario_id!r}: {len(slots)} descriptions "
                                     f"for {len(sel)} selected agents")
            for k, words in enumerate(slots):
                if words is None:
                    continue
                words = self._words(words, scene.scenario_id, k, agent_slots)
                mask[i, k] = True
                if not words:  # the empty description: all <pad>
                    continue
                if len(words) > m - 2:
                    raise ValueError(f"scene {scene.scenario_id!r}, agent slot {k}: "
                                     f"{len(words)} words, at most {m - 2} fit")
                ids[i, k] = torch.tensor(self.vocab.encode(words, max_len=m))
                # an agent token must name one of the scene's selected agents (Agent#k is
                # slot k - 1): a padding slot has no state to attend to
                named = [j for j, t in enumerate(c.agent_token_ids) if bool((ids[i, k] == t).any())]
                if named and max(named) >= len(sel):
                    raise ValueError(f"scene {scene.scenario_id!r}, agent slot {k}: the description "
                                     f"names Agent#{max(named) + 1}, but the scene has "
                                     f"{len(sel)} selected agent(s)")
        return ids, mask

    def _words(self, words, scenario_id: str, slot: int,
               agent_slots: Sequence[int] | None = None) -> list[str]:
        from ..vocab.base import SPECIALS

        if isinstance(words, str):
            tok = getattr(self.vocab, "tokenize", None)
            words = list(tok(words, agent_slots)) if callable(tok) else words.split()
        words = [str(w) for w in words]
        special = [w for w in words if w in SPECIALS]
        if special:
            raise ValueError(f"scene {scenario_id!r}, agent slot {slot}: {special} are special "
                             "tokens, not words (an empty description is an empty list)")
        unk = self.vocab.unk_id
        bad = [w for w in words if self.vocab.token_to_id(w) == unk]
        if bad:
            raise ValueError(f"scene {scenario_id!r}, agent slot {slot}: words {bad} are not in "
                             f"the {getattr(self.vocab, 'kind', '')} vocabulary "
                             f"({self.vocab.size} ids)")
        return words

    @torch.no_grad()
    def predict(self, scenes: Sequence, n_samples: int | None = None,
                descriptions: Sequence | None = None, *, seed: int | None = None,
                greedy: bool = False, batch_size: int = 64,
                generator: torch.Generator | None = None) -> list[ScenePrediction]:
        """Predict Scenes (any mix with the model's future length): world-frame trajectories,
        sentences and attention per selected agent. ``descriptions``: see
        :meth:`encode_descriptions` (the decoder conditions on them instead of sampling).
        Deterministic for a given ``seed`` and the same call (scenes, their order and
        ``batch_size``): one random stream serves the whole call, batch after batch, so a
        scene's samples also depend on the scenes batched before and with it (as with any
        batched sampler); to reproduce one scene's samples alone, predict it alone with its
        seed. ``generator`` instead of ``seed``: a stream that the caller carries on across
        calls (:func:`nlcap.export.export_predictions` predicts chunk after chunk with
        one). Runs in eval mode.
        """
        from ..data import collate

        scenes = list(scenes)
        if not scenes:
            return []
        for s in scenes:
            self.check_time_base(s.n_past, s.dt, f"scene {s.scenario_id!r}")
        enc = self.encode_descriptions(scenes, descriptions)
        if seed is not None and generator is not None:
            raise ValueError("give seed or generator, not both")
        gen = generator
        if seed is not None:
            gen = torch.Generator(device=self.device)
            gen.manual_seed(int(seed))
        was_training = self.training
        self.eval()
        out: list[ScenePrediction] = []
        try:
            for k in range(0, len(scenes), batch_size):
                chunk = scenes[k: k + batch_size]
                batch = collate(chunk, self.config.batch_config()).to(self.device)
                d = dm = None
                if enc is not None:
                    d = enc[0][k: k + batch_size].to(self.device)
                    dm = enc[1][k: k + batch_size].to(self.device)
                res = self(batch, n_samples, descriptions=d, description_mask=dm, generator=gen,
                           greedy=greedy)
                out.extend(self._scene_predictions(chunk, batch, res, dm))
        finally:
            self.train(was_training)
        return out

    def _scene_predictions(self, scenes, batch, res: PredictorOutput, dm) -> list[ScenePrediction]:
        from ..scene import from_frame

        preds = []
        traj = res.trajectories.cpu().numpy()
        for i, s in enumerate(scenes):
            slots = [k for k in range(traj.shape[1]) if bool(batch.agent_mask[i, k])]
            idx = [int(batch.agent_index[i, k]) for k in slots]
            origin = batch.origin[i].cpu().numpy()
            yaw = float(batch.yaw[i])
            world = from_frame(traj[i, slots].astype(np.float64), origin, yaw)
            sentences = ids = att = agt = None
            if res.token_ids is not None:
                ids = res.token_ids[i, slots].cpu().numpy()
                att = res.token_attention[i, slots].cpu().numpy()
                if res.agent_attention is not None:
                    agt = res.agent_attention[i, slots].cpu().numpy()
                if self.vocab is not None:
                    sentences = [[self.vocab.decode(ids[a, n]) for n in range(ids.shape[1])]
                                 for a in range(ids.shape[0])]
            fixed = [bool(dm[i, k]) if dm is not None else False for k in slots]
            preds.append(ScenePrediction(
                scenario_id=s.scenario_id, agent_index=idx,
                track_ids=[s.track_ids[j] for j in idx], trajectories=world,
                sentences=sentences, token_ids=ids, token_attention=att, agent_attention=agt,
                fixed=fixed))
        return preds

