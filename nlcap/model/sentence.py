"""The sentence generator and Gumbel-softmax sampling of descriptions.

The generator embeds the agent's encoder state ``h0`` and concatenates it with a Gaussian
noise vector (the *same* noise that the trajectory decoder gets for that sample: joint
sampling). Two settings:

- ``feedback=True`` (our default): an autoregressive LSTM. Each step also reads the previous
  token (the sampled one while sampling, the reference one under teacher forcing for the
  caption loss), so the generator knows what it has said and where the sentence ends.
- ``feedback=False``: the paper's official code. The same input feeds each of the M steps
  and sampled tokens are not fed back. With the paper's hidden size of 4 this generator has
  to count slots in four numbers; on the embedded default it does not learn where
  ``<eos>`` goes and its most likely sentence repeats one word (README, "Where nlcap departs
  from the paper").

Sampling uses Gumbel-softmax with the straight-through estimator: the forward value is
the hard one-hot of ``argmax(logits + g)``, the gradient that of
``softmax((logits + g) / tau)``. The decoder embeds the one-hot as
``onehot @ embedding.weight`` (see :class:`nlcap.model.decoder.TokenEmbedding`) so the
gradient of the trajectory loss reaches the generator; with feedback the generator embeds
its own previous one-hot the same way. ``straight_through=False`` reproduces the official
code, where the sample becomes an index and no gradient crosses it.
"""

from __future__ import annotations

import torch
from torch import nn

from .encoder import lstm_step, lstm_weights

#: float32 bounds for the uniform draw: -log(-log(U)) stays finite (about -3.1 .. 16.6).
U_LOW, U_HIGH = 1e-10, 1.0 - 1e-7
#: logits are clamped to this magnitude before sampling so that (logits + g) / tau is finite.
LOGIT_CLAMP = 1e4


def gumbel_noise(shape: torch.Size | tuple[int, ...], generator: torch.Generator | None = None,
                 device: torch.device | str | None = None) -> torch.Tensor:
    """Standard Gumbel noise in float32, from a clamped uniform (never inf, never NaN).

    PyTorch's own ``gumbel_softmax`` draws ``-log(Exponential)``, which can be inf.
    """
    u = torch.rand(shape, generator=generator, dtype=torch.float32, device=device)
    return u.clamp_(U_LOW, U_HIGH).log_().neg_().log_().neg_()  # -log(-log(u))


def gumbel_sample(logits: torch.Tensor, tau: float = 1.0, *, hard_grad: bool = True,
                  generator: torch.Generator | None = None, greedy: bool = False,
                  noise_rows: tuple[int, torch.Tensor] | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Sample one token per position from ``logits [..., V]``.

    Returns ``ids [...]`` (long) and, when autograd is recording and ``hard_grad`` is set,
    the straight-through one-hot ``[..., V]`` (forward: exact one-hot; backward: gradient of
    the tempered softmax). Otherwise the second value is None (use the ids).
    ``greedy`` takes ``argmax(logits)`` without noise (the most likely sentence); its
    straight-through gradient is that of ``softmax(logits / tau)``.
    ``noise_rows = (R, rows)``: ``logits [r, V]`` are rows ``rows`` of R; the noise is drawn
    for all R rows and those rows are taken, so the random stream is that of sampling all R.
    """
    if tau <= 0:
        raise ValueError(f"Gumbel-softmax temperature must be positive, got {tau}")
    z = logits.float().clamp(-LOGIT_CLAMP, LOGIT_CLAMP)
    if not greedy:
        if noise_rows is None:
            z = z + gumbel_noise(z.shape, generator, z.device)
        else:
            total, rows = noise_rows
            z = z + gumbel_noise((total,) + tuple(z.shape[1:]), generator, z.device)[rows]
    ids = z.max(dim=-1).indices  # = argmax (the first maximum), faster on CPU
    if not (hard_grad and torch.is_grad_enabled() and logits.requires_grad):
        return ids, None
    soft = torch.softmax(z / tau, dim=-1)
    hard = torch.zeros_like(soft).scatter_(-1, ids.unsqueeze(-1), 1.0)
    return ids, hard - soft.detach() + soft


def description_mask(ids: torch.Tensor, pad_id: int, eos_id: int) -> torch.Tensor:
    """Positions of ``ids [..., M]`` the decoder reads: not ``<pad>`` and not after the first
    ``<eos>`` (the ``<eos>`` itself is kept). Returns bool ``[..., M]``."""
    eos = ids == eos_id
    after = (torch.cumsum(eos.long(), dim=-1) - eos.long()) > 0
    return (ids != pad_id) & ~after


def clean_ids(ids: torch.Tensor, pad_id: int, eos_id: int) -> torch.Tensor:
    """``ids`` with every position the decoder does not read set to ``<pad>``."""
    return torch.where(description_mask(ids, pad_id, eos_id), ids, torch.full_like(ids, pad_id))


class SentenceGenerator(nn.Module):
    """``h0 [R, D]`` and noise ``z [R, Z]`` -> token logits ``[R, M, V]`` and a sample.

    The layout of a description is fixed (``<bos>``, words, ``<eos>``, ``<pad>``...), so the
    logits obey it: slot 0 is always ``<bos>``, and later slots never hold ``<bos>``,
    ``<pad>`` (the decoder stops reading at the first ``<eos>``) or any id in ``forbid``
    (``<unk>`` for the closed synthetic vocabulary). Masked logits are ``-LOGIT_CLAMP``, so
    the softmax and the cross-entropy stay finite; the constraint costs no capacity to learn.
    ``bos_id=None`` switches the constraint off.
    """

    def __init__(self, in_dim: int, hidden: int, noise_dim: int, vocab_size: int,
                 max_tokens: int, dropout: float = 0.0, bos_id: int | None = None,
                 pad_id: int = 0, forbid: tuple[int, ...] = (), feedback: bool = True):
        super().__init__()
        self.max_tokens = max_tokens
        self.feedback = bool(feedback)
        self.embed_in = nn.Linear(in_dim, hidden)
        self.token_in = nn.Embedding(vocab_size, hidden) if self.feedback else None
        self.lstm = nn.LSTM(hidden * (2 if self.feedback else 1) + noise_dim, hidden,
                            batch_first=True)
        self.drop = nn.Dropout(dropout)
        self.out = nn.Linear(hidden, vocab_size)
        mask = torch.zeros(max_tokens, vocab_size)
        if bos_id is not None:
            mask[0] = -LOGIT_CLAMP
            mask[0, bos_id] = 0.0
            mask[1:, [bos_id, pad_id, *forbid]] = -LOGIT_CLAMP
        self.register_buffer("layout_mask", mask)  # saved: from_pretrained rebuilds on meta

    def _constrain(self, logits: torch.Tensor, slots: slice | int,
                   keep: torch.Tensor | None = None,
                   forbid: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Impose the layout on ``logits`` of ``slots``: forbidden tokens get
        -LOGIT_CLAMP. ``keep`` (``layout_mask == 0``, all slots) may be passed in when it
        serves many calls. ``forbid = (cols [K], rows [R, K] bool)``: per row, token ids
        ``cols`` that row may not say either (an ``Agent#k`` whose slot the scene lacks)."""
        lm = self.layout_mask[slots]
        ok = (lm == 0) if keep is None else keep[slots]
        # allowed logits are clamped above the forbidden value, so that the layout holds even
        # for logits below -LOGIT_CLAMP or infinite (no inf * 0 = NaN); ordinary logits pass
        # unchanged, and so does their gradient
        out = torch.where(ok, logits.clamp(-LOGIT_CLAMP / 2, LOGIT_CLAMP), lm)
        if forbid is not None:
            cols, rows = forbid
            if rows.shape != (out.shape[0], cols.numel()):
                raise ValueError(f"forbid rows must be [R={out.shape[0]}, K={cols.numel()}], "
                                 f"got {tuple(rows.shape)}")
            sub = out.index_select(-1, cols)
            rmask = rows if out.dim() == 2 else rows.unsqueeze(1)  # [R, K] / [R, 1, K]
            sub = torch.where(rmask, sub.new_tensor(-LOGIT_CLAMP), sub)
            out = out.index_copy(out.dim() - 1, cols, sub)
        return out

    def forward(self, h0: torch.Tensor, z: torch.Tensor,
                reference: torch.Tensor | None = None,
                forbid: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """Logits ``[R, M, V]``. With feedback, ``reference [R, M]`` (token ids) is read as
        the previous token at each step (teacher forcing: the caption loss's logits); it is
        required then, since free-running logits depend on the sample (use :meth:`sample`).
        ``forbid``: per-row token ids the row may not say (see :meth:`_constrain`)."""
        x = torch.cat([self.embed_in(h0), z], dim=-1)
        x = x.unsqueeze(1).expand(x.shape[0], self.max_tokens, x.shape[-1])
        if self.feedback:
            if reference is None:
                raise ValueError("a feedback generator's logits need the reference tokens "
                                 "(teacher forcing); sample() gives free-running ones")
            prev = self.token_in(reference[:, :-1])
            prev = torch.cat([torch.zeros_like(prev[:, :1]), prev], dim=1)
            x = torch.cat([x, prev], dim=-1)
        out, _ = self.lstm(x.contiguous())
        return self._constrain(self.out(self.drop(out)), slice(None), forbid=forbid)

    def sample(self, h0: torch.Tensor, z: torch.Tensor, tau: float = 1.0, *,
               hard_grad: bool = True, generator: torch.Generator | None = None,
               greedy: bool = False, noise_rows: tuple[int, torch.Tensor] | None = None,
               forbid: tuple[torch.Tensor, torch.Tensor] | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Free-running sample: ``(logits [R, M, V], ids [R, M], onehot [R, M, V] or None)``
        (see :func:`gumbel_sample`; with feedback each step reads the previous sample,
        through its straight-through one-hot when there is one). ``noise_rows = (R_all,
        rows)``: ``h0`` and ``z`` are rows ``rows`` of R_all; each row gets the Gumbel noise
        it would get if all R_all rows were sampled (the random stream is unchanged).
        ``forbid``: per-row token ids the row may not say (see :meth:`_constrain`; its rows
        are those of ``h0``)."""
        if not self.feedback:
            logits = self(h0, z, forbid=forbid)
            ids, onehot = gumbel_sample(logits, tau, hard_grad=hard_grad, generator=generator,
                                        greedy=greedy, noise_rows=noise_rows)
            return logits, ids, onehot
        x = torch.cat([self.embed_in(h0), z], dim=-1)
        r = x.shape[0]
        hid = self.out.in_features
        h = c = x.new_zeros(r, hid)
        prev = x.new_zeros(r, hid)
        w = lstm_weights(self.lstm)
        keep = self.layout_mask == 0  # for _constrain, once for all slots
        all_logits, all_ids, all_hot = [], [], []
        for t in range(self.max_tokens):
            # one step of self.lstm
            xt = torch.cat([x, prev], dim=-1)
            h, c = lstm_step(xt, h, c, w)
            lg = self._constrain(self.out(self.drop(h)), t, keep, forbid)
            ids, hot = gumbel_sample(lg, tau, hard_grad=hard_grad, generator=generator,
                                     greedy=greedy, noise_rows=noise_rows)
            prev = self.token_in(ids) if hot is None else hot @ self.token_in.weight
            all_logits.append(lg)
            all_ids.append(ids)
            all_hot.append(hot)
        onehot = None if all_hot[0] is None else torch.stack(all_hot, dim=1)
        return torch.stack(all_logits, dim=1), torch.stack(all_ids, dim=1), onehot
