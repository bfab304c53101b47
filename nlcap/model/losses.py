"""Training losses: pure functions of tensors (shapes in each docstring).

- :func:`min_ade_joint`: the paper's min-of-N ADE over the *joint* scene (all agents of a
  sample together, as in the official code), averaged over scenes.
- :func:`caption_cross_entropy`: token cross-entropy over the non-``<pad>`` positions of
  agents that have a description.
- :func:`discriminator_bce` / :func:`generator_bce`: the GAN's binary cross-entropies.

Every mean is over valid entries only; a batch with no valid entry gives a zero that still
belongs to the autograd graph (so ``loss.backward()`` always works).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _zero(like: torch.Tensor) -> torch.Tensor:
    return like.sum() * 0.0


def joint_ade(pred: torch.Tensor, future: torch.Tensor, future_valid: torch.Tensor,
              agent_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-scene, per-sample ADE over all valid (agent, step) pairs.

    pred ``[B, A, N, T, 2]``, future ``[B, A, T, 2]``, future_valid ``[B, A, T]``,
    agent_mask ``[B, A]`` -> ade ``[B, N]`` (metres) and count ``[B]`` of valid pairs
    (scenes with count 0 have ade 0).
    """
    if pred.dim() != 5 or pred.shape[-1] != 2:
        raise ValueError(f"pred must be [B, A, N, T, 2], got {tuple(pred.shape)}")
    if future.shape != pred.shape[:2] + pred.shape[3:]:
        raise ValueError(f"future {tuple(future.shape)} does not match pred {tuple(pred.shape)} "
                         "(expected [B, A, T, 2])")
    m = (future_valid.bool() & agent_mask.bool().unsqueeze(-1)).to(pred.dtype)  # [B, A, T]
    err = torch.linalg.norm(pred - future.unsqueeze(2), dim=-1)  # [B, A, N, T]
    err = torch.where(m.unsqueeze(2) > 0, err, torch.zeros_like(err))
    count = m.sum(dim=(1, 2))
    ade = err.sum(dim=(1, 3)) / count.clamp(min=1).unsqueeze(-1)
    return ade, count


def min_ade_joint(pred: torch.Tensor, future: torch.Tensor, future_valid: torch.Tensor,
                  agent_mask: torch.Tensor) -> torch.Tensor:
    """min over the N samples of the joint-scene ADE, averaged over scenes with a valid
    future. Shapes as :func:`joint_ade`; returns a scalar (metres)."""
    ade, count = joint_ade(pred, future, future_valid, agent_mask)
    ok = count > 0
    if not bool(ok.any()):
        return _zero(pred)
    return ade.amin(dim=1)[ok].mean()


def caption_cross_entropy(logits: torch.Tensor, tokens: torch.Tensor, has_tokens: torch.Tensor,
                          pad_id: int = 0) -> torch.Tensor:
    """Mean token cross-entropy (nats) over positions ``tokens != pad`` of agents with
    ``has_tokens``. The ``<bos>`` slot counts too: the generator's layout forces it, so its
    term is about 0 and the mean is that of the words and ``<eos>`` times (k + 1) / (k + 2)
    for k words (kept so, as every measured table was trained with it).

    logits ``[B, A, N, M, V]`` (every sample's logits are scored against the one
    reference) or ``[B, A, M, V]``; tokens ``[B, A, M]`` (long); has_tokens ``[B, A]``.
    """
    if logits.dim() == 4:
        logits = logits.unsqueeze(2)
    if logits.dim() != 5:
        raise ValueError(f"logits must be [B, A, N, M, V] or [B, A, M, V], got {tuple(logits.shape)}")
    b, a, n, m, v = logits.shape
    if tokens.shape != (b, a, m):
        raise ValueError(f"tokens {tuple(tokens.shape)} do not match logits {tuple(logits.shape)}")
    if int(tokens.max()) >= v or int(tokens.min()) < 0:
        raise ValueError(f"token ids outside 0..{v - 1} (vocabulary size {v})")
    mask = (tokens != pad_id) & has_tokens.bool().unsqueeze(-1)  # [B, A, M]
    if not bool(mask.any()):
        return _zero(logits)
    tgt = tokens.unsqueeze(2).expand(b, a, n, m)
    ce = F.cross_entropy(logits.float().reshape(-1, v), tgt.reshape(-1), reduction="none")
    ce = ce.reshape(b, a, n, m)
    w = mask.unsqueeze(2).expand(b, a, n, m).to(ce.dtype)
    return (ce * w).sum() / w.sum()


def _masked_bce(logits: torch.Tensor, target: float, mask: torch.Tensor) -> torch.Tensor:
    mask = mask.bool()
    if not bool(mask.any()):
        return _zero(logits)
    t = torch.full_like(logits, target)
    loss = F.binary_cross_entropy_with_logits(logits, t, reduction="none")
    return loss[mask].mean()


def discriminator_bce(real_logits: torch.Tensor, fake_logits: torch.Tensor,
                      real_mask: torch.Tensor, fake_mask: torch.Tensor) -> torch.Tensor:
    """BCE of the discriminator: real -> 1, fake -> 0, each averaged over its valid agents,
    then summed. real_logits ``[...]`` with real_mask of the same shape; likewise fake."""
    return _masked_bce(real_logits, 1.0, real_mask) + _masked_bce(fake_logits, 0.0, fake_mask)


def generator_bce(fake_logits: torch.Tensor, fake_mask: torch.Tensor) -> torch.Tensor:
    """BCE of the generator (non-saturating): fake -> 1, averaged over valid agents."""
    return _masked_bce(fake_logits, 1.0, fake_mask)
