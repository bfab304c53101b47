"""The discriminator of the GAN loss.

As in the official code it sees no language: an LSTM over one agent's whole trajectory (the
observed past and a real or predicted future, in the agent's frame), then an MLP to one
logit ("real"). Per step it reads ``[x/s, y/s, dx, dy, valid]``; a fake future is masked
with the *real* future's validity so the mask pattern cannot give fakes away.

The past is the same for an agent's real future and its N predicted ones, so it is encoded
once and the LSTM continues from that state over each future (exactly the LSTM over the
concatenated sequence, computed once instead of N + 1 times).
"""

from __future__ import annotations

import torch
from torch import nn

from .encoder import lstm_weights, step_displacements


class TrajectoryDiscriminator(nn.Module):
    """``past [R, Tp, 2]``, ``past_valid [R, Tp]``, ``futures [R, K, Tf, 2]``,
    ``future_valid [R, Tf]`` (agent frame; K futures per agent, e.g. the real one or the N
    samples) -> logits ``[R, K]``."""

    def __init__(self, hidden: int = 32, scale: float = 10.0):
        super().__init__()
        self.scale = scale
        self.lstm = nn.LSTM(5, hidden, batch_first=True)
        self.head = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def _features(self, pts: torch.Tensor, val: torch.Tensor, prev: torch.Tensor | None,
                  prev_valid: torch.Tensor | None) -> torch.Tensor:
        vm = val.unsqueeze(-1).to(pts.dtype)
        pts = pts * vm
        disp = step_displacements(pts, val)
        if prev is not None:  # displacement from the last past step into the first future one
            ok = (val[..., 0] & prev_valid).unsqueeze(-1).to(pts.dtype)
            disp[..., 0, :] = (pts[..., 0, :] - prev) * ok
        return torch.cat([pts / self.scale, disp, vm], dim=-1)

    def _final_state(self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """The LSTM's last ``(h, c)`` (each ``[R, H]``) over ``x [R, T, 5]`` from ``state``.

        Under autograd one step at a time with the LSTMCell kernel, whose backward is about
        1.5 times faster on CPU than the fused kernel's at these sizes; else the fused
        kernel."""
        lstm = self.lstm
        w = lstm_weights(lstm)
        tracked = x.requires_grad or any(p.requires_grad for p in w) or (
            state is not None and any(s.requires_grad for s in state))
        if not (torch.is_grad_enabled() and tracked):
            _, (h, c) = lstm(x, None if state is None else tuple(s.unsqueeze(0) for s in state))
            return h[0], c[0]
        if state is None:
            z = x.new_zeros(x.shape[0], lstm.hidden_size)
            state = (z, z)
        h, c = state
        # unbind, not x[:, t]: the backward stacks the T step gradients once instead of
        # summing T zero-padded copies of x (the same values)
        for xt in x.unbind(1):
            h, c = torch.lstm_cell(xt, (h, c), *w)
        return h, c

    def forward(self, past: torch.Tensor, past_valid: torch.Tensor, futures: torch.Tensor,
                future_valid: torch.Tensor) -> torch.Tensor:
        r, k, tf, _ = futures.shape
        past_valid, future_valid = past_valid.bool(), future_valid.bool()
        h, c = self._final_state(self._features(past, past_valid, None, None), None)
        last = past[:, -1] * past_valid[:, -1:].to(past.dtype)
        fv = future_valid.unsqueeze(1).expand(r, k, tf)
        x = self._features(futures, fv, last.unsqueeze(1), past_valid[:, -1:].expand(r, k))
        rep = lambda s: s.unsqueeze(1).expand(r, k, s.shape[-1]).reshape(r * k, -1)  # noqa: E731
        h, _ = self._final_state(x.reshape(r * k, tf, -1), (rep(h), rep(c)))
        return self.head(h).reshape(r, k)
