"""The scene encoder shared by every decoder variant: map, agents, interaction -> ``h0``.

Everything here reads a :class:`nlcap.data.Batch` (the focal agent's frame at t = 0) and
respects its masks: values at invalid past steps, in padded lanes and in padded agent slots
never reach an output (they are multiplied by their mask or excluded from attention).

Each agent is encoded in its *own* frame (origin: its position at t = 0; x axis: its heading
estimated from its observed past, see :func:`agent_frames`), so that "turn left" means the
same motion for every agent; the decoder predicts in that frame and
:func:`agent_to_focal` maps predictions back to the focal frame.

Shapes: B scenes, A agent slots, Tp past steps, L lanes, P points per lane, D sizes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

NEG = -1e9  # logit for masked entries: exp() underflows to exactly 0 in float32


class PreparedMask(NamedTuple):
    """A mask made ready for :func:`masked_softmax` once, for a mask that serves many calls
    (see :func:`prepare_mask`)."""

    off: torch.Tensor  # bool, True where masked
    on: torch.Tensor  # the mask as 0/1 in the scores' dtype


def lstm_weights(lstm: nn.LSTM) -> list[torch.Tensor]:
    """A one-layer ``nn.LSTM``'s weights in the order :func:`lstm_seq` takes them."""
    return [lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0]


def lstm_seq(x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
             weights: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One-layer LSTM over sequence-first ``x [T, R, I]`` from ``state`` (``h, c``, each
    ``[1, R, H]``) with ``weights`` (:func:`lstm_weights` order): ``(out [T, R, H], h, c)``.

    The fused kernel that ``nn.LSTM`` calls, called directly: the module's Python wrapper
    (checks, flattening, permutes) costs more than the kernel at the sizes used here. The
    positional flags of ``torch.lstm`` are has_biases, num_layers, dropout, train,
    bidirectional, batch_first. ``train`` follows autograd, not the module's mode: the
    kernel keeps what its backward needs only when it is set, and dropout is 0 anyway.
    """
    return torch.lstm(x, state, weights, True, 1, 0.0, torch.is_grad_enabled(), False, False)


def lstm_step(x: torch.Tensor, h: torch.Tensor, c: torch.Tensor, weights: list[torch.Tensor]
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """One step of that LSTM on ``x [R, I]``, ``h, c [R, H]`` -> ``(h, c)``. The same math
    through two kernels: under autograd the LSTMCell one (its backward is faster at
    training batch sizes), without it the fused sequence one (faster forward)."""
    if torch.is_grad_enabled():
        return torch.lstm_cell(x, (h, c), *weights)
    _, h, c = lstm_seq(x.unsqueeze(0), (h.unsqueeze(0), c.unsqueeze(0)), weights)
    return h[0], c[0]


def prepare_mask(mask: torch.Tensor, dtype: torch.dtype = torch.float32) -> PreparedMask:
    mask = mask.bool()
    return PreparedMask(~mask, mask.to(dtype))


def masked_softmax(scores: torch.Tensor, mask: torch.Tensor | PreparedMask,
                   dim: int = -1) -> torch.Tensor:
    """Softmax over ``dim`` restricted to ``mask``; rows with nothing valid give all zeros.

    Masked entries get weight exactly 0 (so their values cannot leak), and no NaN appears
    even when a whole row is masked. Written out rather than ``torch.softmax``: for the
    short rows here it is several times faster on CPU, and it never feeds ``exp`` the huge
    negative numbers that send it down a slow path (exponents are clamped at -80, where a
    weight is below 2e-35 of the largest). ``mask`` may come from :func:`prepare_mask`.
    """
    if not isinstance(mask, PreparedMask):
        mask = prepare_mask(mask, scores.dtype)
    top = scores.masked_fill(mask.off, NEG).amax(dim=dim, keepdim=True)
    top = torch.where(top > NEG / 2, top, 0.0).detach()
    # valid entries are <= 0 here already; masked ones are set to 0 (whatever they held,
    # NaN included) so exp stays finite, and multiplied by 0 next
    x = (scores - top).clamp(min=-80.0, max=0.0).masked_fill(mask.off, 0.0)  # NaN/inf too
    e = torch.exp(x) * mask.on
    return e / e.sum(dim=dim, keepdim=True).clamp_min(1e-30)


def rot(yaw: torch.Tensor) -> torch.Tensor:
    """``[..., 2, 2]`` matrices that map vectors of a frame with heading ``yaw`` to its parent.

    ``parent = R @ local``; ``local = R^T @ parent``.
    """
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def to_local(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Points ``[..., K, 2]`` of the parent frame into the frame ``(origin [..., 2], yaw [...])``."""
    r = rot(yaw)  # [..., 2, 2]
    return (points - origin.unsqueeze(-2)) @ r  # (p - o) R == (R^T (p - o))^T


def to_parent(points: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_local`: ``R p + o``, written out (for many frames of few points
    a batch of 2 x 2 matrix products is slower on CPU)."""
    c, s = torch.cos(yaw).unsqueeze(-1), torch.sin(yaw).unsqueeze(-1)
    px, py = points[..., 0], points[..., 1]
    return torch.stack([px * c - py * s, px * s + py * c], dim=-1) + origin.unsqueeze(-2)


def agent_frames(past: torch.Tensor, past_valid: torch.Tensor, agent_mask: torch.Tensor,
                 min_travel: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """Each agent's frame at t = 0 in the focal frame: origin ``[B, A, 2]``, yaw ``[B, A]``.

    The origin is the agent's position at t = 0 (the last past step). The yaw is the
    direction from the latest earlier valid position that lies at least ``min_travel`` m
    away to the position at t = 0 (only the observed past is read: causal). Agents that
    moved less than that keep the focal frame's axis (yaw 0). Slot 0 is the focal agent,
    whose frame is the batch frame itself (yaw exactly 0). Padded slots get (0, 0), 0.
    """
    t0 = past[:, :, -1]  # [B, A, 2]
    valid = past_valid & agent_mask.unsqueeze(-1)
    d = torch.linalg.norm(t0.unsqueeze(2) - past, dim=-1)  # [B, A, Tp]
    ok = valid & (d >= min_travel)
    tp = past.shape[2]
    steps = torch.arange(tp, device=past.device).expand_as(ok)
    last = torch.where(ok, steps, torch.full_like(steps, -1)).amax(dim=-1)  # [B, A]
    src = torch.gather(past, 2, last.clamp(min=0)[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    v = t0 - src
    yaw = torch.atan2(v[..., 1], v[..., 0])
    yaw = torch.where(last >= 0, yaw, torch.zeros_like(yaw))
    yaw = torch.cat([torch.zeros_like(yaw[:, :1]), yaw[:, 1:]], dim=1)
    m = agent_mask.to(past.dtype)
    return t0 * m.unsqueeze(-1), yaw * m


def agent_to_focal(local: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Agent-frame points ``[B, A, ..., K, 2]`` into the focal frame.

    ``origin [B, A, 2]`` and ``yaw [B, A]`` are broadcast over the middle dimensions.
    """
    extra = local.dim() - 4  # dims between A and K
    o = origin.reshape(origin.shape[:2] + (1,) * extra + (2,))
    y = yaw.reshape(yaw.shape[:2] + (1,) * extra)
    return to_parent(local, o, y)


def step_displacements(points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per-step displacement ``[..., T, 2]`` (t-1 -> t), zero where either end is invalid."""
    d = torch.zeros_like(points)
    ok = (valid[..., 1:] & valid[..., :-1]).unsqueeze(-1)
    d[..., 1:, :] = (points[..., 1:, :] - points[..., :-1, :]) * ok
    return d


class MapEncoder(nn.Module):
    """VectorNet-style lane encoder, seen from each agent's frame.

    Polyline subgraph: every lane segment (start, end, attributes) goes through a layer, is
    combined with the max over its lane (``W [h, max h]``, computed as ``W_a h + W_b max h``),
    goes through the second layer and is max-pooled into one lane vector; then
    self-attention over the lanes (the global graph), with a learned always-valid
    "no lane" slot so that scenes without lanes stay defined.

    In: lanes_local ``[B, A, K, P, 2]`` (metres, agent frame), lane_attr ``[B, A, K, F]``,
    lane_mask ``[B, A, K]``. Out: lane features ``[B, A, K + 1, D]`` (slot 0 is the null
    lane) and their mask ``[B, A, K + 1]``.
    """

    def __init__(self, dim: int = 32, attr_dim: int = 4, heads: int = 2, scale: float = 10.0):
        super().__init__()
        self.dim, self.scale = dim, scale
        self.seg1 = nn.Linear(4 + attr_dim, dim)
        self.seg2 = nn.Linear(dim, dim)
        self.seg2_pool = nn.Linear(dim, dim, bias=False)
        self.null = nn.Parameter(torch.zeros(dim))
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)

    #: lanes per pass of the polyline subgraph: its per-segment tensors (P-1 x D per lane)
    #: then stay in cache; 2048 lanes run about twice as fast on CPU as 16384 in one pass
    chunk_lanes: int = 2048

    def forward(self, lanes_local: torch.Tensor, lane_attr: torch.Tensor,
                lane_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, a, k, p, _ = lanes_local.shape
        n = b * a * k
        x = (lanes_local / self.scale).reshape(n, p, 2)
        attr = lane_attr.reshape(n, -1)
        parts = [self._polylines(x[i:i + self.chunk_lanes], attr[i:i + self.chunk_lanes])
                 for i in range(0, n, self.chunk_lanes)]
        lane = parts[0] if len(parts) == 1 else torch.cat(parts)
        lane = lane.reshape(b, a, k, self.dim) * lane_mask.unsqueeze(-1).to(lane.dtype)
        lane = torch.cat([self.null.expand(b, a, 1, self.dim), lane], dim=2)
        mask = torch.cat([torch.ones_like(lane_mask[..., :1]), lane_mask], dim=-1)  # [B, A, K+1]
        flat = lane.reshape(b * a, k + 1, self.dim)
        out = self._attend(flat, mask.reshape(b * a, k + 1))
        out = self.norm(flat + out).reshape(b, a, k + 1, self.dim)
        return out * mask.unsqueeze(-1).to(out.dtype), mask

    def _polylines(self, x: torch.Tensor, attr: torch.Tensor) -> torch.Tensor:
        """The polyline subgraph: points ``[N, P, 2]`` (scaled) and attributes ``[N, F]`` of
        N lanes -> ``[N, D]``."""
        w = self.seg1.weight  # [D, 4 + F]: segment ends and lane attributes enter apart
        seg = torch.cat([x[:, :-1], x[:, 1:]], dim=-1)  # [N, P-1, 4]
        h = seg @ w[:, :4].T
        h += (attr @ w[:, 4:].T + self.seg1.bias).unsqueeze(-2)
        h = h.relu_()  # [N, P-1, D]
        pooled = self.seg2_pool(h.amax(dim=-2)) + self.seg2.bias  # [N, D]
        # max_i relu(W h_i + p) = relu(max_i (W h_i) + p): p is the same for every segment
        # of a lane (and x -> relu(x + p) is monotone), so add and relu after the max
        return ((h @ self.seg2.weight.T).amax(dim=-2) + pooled).relu_()

    def _attend(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``self.attn(x, x, x, key_padding_mask=~mask, need_weights=False)`` through
        ``scaled_dot_product_attention`` with the module's weights, about twice as fast on CPU
        at these sizes. ``mask [N, L]``: True where a key is valid (the null
        lane always is)."""
        att = self.attn
        n, length, d = x.shape
        heads = att.num_heads
        q, k, v = F.linear(x, att.in_proj_weight, att.in_proj_bias).split(d, dim=-1)
        split = lambda t: t.reshape(n, length, heads, d // heads).transpose(1, 2)  # noqa: E731
        o = F.scaled_dot_product_attention(split(q), split(k), split(v),
                                           attn_mask=mask[:, None, None, :],
                                           dropout_p=att.dropout if self.training else 0.0)
        return att.out_proj(o.transpose(1, 2).reshape(n, length, d))


def nearest_lanes(lanes: torch.Tensor, lane_mask: torch.Tensor, lane_attr: torch.Tensor,
                  origin: torch.Tensor, yaw: torch.Tensor, k: int):
    """Each agent's ``k`` nearest valid lanes, in its own frame.

    lanes ``[B, L, P, 2]`` (focal frame), lane_mask ``[B, L]``, lane_attr ``[B, L, F]``,
    origin ``[B, A, 2]``, yaw ``[B, A]`` -> lanes_local ``[B, A, K, P, 2]``,
    mask ``[B, A, K]``, attr ``[B, A, K, F]`` with K = min(k, L); nearest by the distance
    from the agent to the lane's closest point. Padded lanes are never chosen while a valid
    one is left; chosen padded lanes are masked and zeroed.
    """
    b, l, p, _ = lanes.shape
    a = origin.shape[1]
    kk = min(int(k), l)
    pts = lanes.reshape(b, 1, l * p, 2).expand(b, a, l * p, 2)
    local = to_local(pts, origin, yaw).reshape(b, a, l, p, 2)
    dist = torch.linalg.norm(local, dim=-1).amin(dim=-1)  # [B, A, L]
    dist = dist.masked_fill(~lane_mask.unsqueeze(1), float("inf"))
    idx = torch.topk(dist, kk, dim=-1, largest=False, sorted=True).indices  # [B, A, K]
    mask = torch.gather(lane_mask.unsqueeze(1).expand(b, a, l), 2, idx)
    sel = torch.gather(local, 2, idx[..., None, None].expand(b, a, kk, p, 2))
    sel = sel * mask[..., None, None].to(sel.dtype)
    f = lane_attr.shape[-1]
    attr = torch.gather(lane_attr.unsqueeze(1).expand(b, a, l, f), 2,
                        idx.unsqueeze(-1).expand(b, a, kk, f))
    return sel, mask, attr * mask.unsqueeze(-1).to(attr.dtype)


class AgentEncoder(nn.Module):
    """Per-agent LSTM over the observed past, in the agent's frame, with a map encoding.

    The agent's map encoding is an attention of its state at t = 0 over its lane features
    (dot product minus a learned multiple of the distance from the agent to each lane's
    nearest point; the null lane has a learned logit). It is concatenated with every step's
    features ``[x/s, y/s, dx, dy, valid]`` before the LSTM; invalid steps feed zeros. The
    output is the LSTM's last state (t = 0) through a linear layer.

    In: past_local ``[B, A, Tp, 2]``, past_valid ``[B, A, Tp]``, lane features and mask from
    :class:`MapEncoder`, lanes_local ``[B, A, K, P, 2]``. Out: ``[B, A, out_dim]``.
    """

    def __init__(self, map_dim: int = 32, hidden: int = 32, out_dim: int = 32,
                 scale: float = 10.0):
        super().__init__()
        self.scale = scale
        self.query = nn.Linear(5, map_dim)
        self.key = nn.Linear(map_dim, map_dim)
        self.dist_weight = nn.Parameter(torch.tensor(0.5))
        self.null_logit = nn.Parameter(torch.tensor(0.0))
        self.lstm = nn.LSTM(5 + map_dim, hidden, batch_first=True)
        self.out = nn.Linear(hidden, out_dim)

    def forward(self, past_local: torch.Tensor, past_valid: torch.Tensor, lane_feat: torch.Tensor,
                lane_feat_mask: torch.Tensor, lanes_local: torch.Tensor) -> torch.Tensor:
        b, a, tp, _ = past_local.shape
        vm = past_valid.unsqueeze(-1).to(past_local.dtype)
        pos = past_local * vm
        disp = step_displacements(pos, past_valid)
        feat = torch.cat([pos / self.scale, disp, vm], dim=-1)  # [B, A, Tp, 5]
        # map encoding from the state at t = 0 (the agent's frame origin)
        q = self.query(feat[:, :, -1])  # [B, A, D]
        k = self.key(lane_feat)  # [B, A, L+1, D]
        logits = (k @ q.unsqueeze(-1)).squeeze(-1) / math.sqrt(k.shape[-1])  # [B, A, L+1]
        dist = torch.linalg.norm(lanes_local, dim=-1).amin(dim=-1) / self.scale  # [B, A, K]
        pen = torch.cat([-self.null_logit.expand(b, a, 1), dist], dim=-1)
        w = masked_softmax(logits - F.softplus(self.dist_weight) * pen, lane_feat_mask)
        ctx = (w.unsqueeze(-2) @ lane_feat).squeeze(-2)  # [B, A, D]
        # the LSTM's input built sequence-first [Tp, B * A, 5 + D] (no transposed copies)
        vt = vm.permute(2, 0, 1, 3)
        x = torch.cat([feat.permute(2, 0, 1, 3),
                       ctx.unsqueeze(0).expand(tp, b, a, ctx.shape[-1]) * vt], dim=-1)
        lstm = self.lstm
        z = x.new_zeros(1, b * a, lstm.hidden_size)
        _, h, _ = lstm_seq(x.reshape(tp, b * a, -1), (z, z), lstm_weights(lstm))
        return self.out(h[0]).reshape(b, a, -1)


class InteractionGNN(nn.Module):
    """Message passing over the scene's agents (fully connected among valid slots).

    Edge j -> i carries j's state, i's state and j's pose in i's frame
    ``[dx/s, dy/s, cos dyaw, sin dyaw, dist/s]``; messages are max-pooled over valid senders
    (zero when an agent is alone) and added to the receiver through an MLP (residual).

    In: x ``[B, A, D]``, origin ``[B, A, 2]``, yaw ``[B, A]``, agent_mask ``[B, A]``.
    Out: ``[B, A, D]``, zero in padded slots.
    """

    def __init__(self, dim: int = 32, layers: int = 2, scale: float = 10.0):
        super().__init__()
        self.scale = scale
        self.msg = nn.ModuleList(
            nn.Sequential(nn.Linear(2 * dim + 5, dim), nn.ReLU(), nn.Linear(dim, dim))
            for _ in range(layers))
        self.upd = nn.ModuleList(
            nn.Sequential(nn.Linear(2 * dim, dim), nn.ReLU(), nn.Linear(dim, dim))
            for _ in range(layers))
        self.norm = nn.ModuleList(nn.LayerNorm(dim) for _ in range(layers))

    def forward(self, x: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor,
                agent_mask: torch.Tensor) -> torch.Tensor:
        b, a, d = x.shape
        m = agent_mask.to(x.dtype).unsqueeze(-1)
        rel = to_local(origin.unsqueeze(1).expand(b, a, a, 2), origin, yaw)  # [B, i, j, 2]
        dyaw = yaw.unsqueeze(1) - yaw.unsqueeze(2)  # yaw_j - yaw_i
        edge = torch.cat([rel / self.scale, torch.cos(dyaw)[..., None], torch.sin(dyaw)[..., None],
                          torch.linalg.norm(rel, dim=-1, keepdim=True) / self.scale], dim=-1)
        eye = torch.eye(a, dtype=torch.bool, device=x.device)
        emask = agent_mask.unsqueeze(1) & agent_mask.unsqueeze(2) & ~eye  # [B, i, j]
        x = x * m
        for msg, upd, norm in zip(self.msg, self.upd, self.norm):
            xi = x.unsqueeze(2).expand(b, a, a, d)
            xj = x.unsqueeze(1).expand(b, a, a, d)
            mm = msg(torch.cat([xi, xj, edge], dim=-1))
            mm = mm.masked_fill(~emask.unsqueeze(-1), NEG).amax(dim=2)
            mm = torch.where(emask.any(dim=2, keepdim=True), mm, torch.zeros_like(mm))
            x = norm(x + upd(torch.cat([x, mm], dim=-1))) * m
        return x


class SceneEncoder(nn.Module):
    """Map encoder + agent encoder + interaction GNN -> ``h0 [B, A, D]`` per agent slot.

    Also returns each agent's frame (origin ``[B, A, 2]`` and yaw ``[B, A]`` in the focal
    frame) and its last observed per-step displacement in its own frame ``[B, A, 2]``
    (the decoder's initial state).
    """

    def __init__(self, map_dim: int = 32, agent_hidden: int = 32, out_dim: int = 32,
                 n_agent_types: int = 7, attr_dim: int = 4, gnn_layers: int = 2,
                 map_heads: int = 2, lanes_per_agent: int = 16):
        super().__init__()
        self.lanes_per_agent = lanes_per_agent
        self.map = MapEncoder(map_dim, attr_dim, heads=map_heads)
        self.agent = AgentEncoder(map_dim, agent_hidden, out_dim)
        self.type_embed = nn.Embedding(n_agent_types, out_dim)
        self.gnn = InteractionGNN(out_dim, gnn_layers)

    def forward(self, batch) -> dict[str, torch.Tensor]:
        agent_mask = batch.agent_mask.bool()
        past_valid = batch.past_valid.bool() & agent_mask.unsqueeze(-1)
        past = batch.past * past_valid.unsqueeze(-1).to(batch.past.dtype)
        origin, yaw = agent_frames(past, past_valid, agent_mask)
        past_local = to_local(past, origin, yaw) * past_valid.unsqueeze(-1).to(past.dtype)
        lane_mask = batch.lane_mask.bool()
        lanes = batch.lanes * lane_mask[..., None, None].to(batch.lanes.dtype)
        lane_attr = batch.lane_attr * lane_mask.unsqueeze(-1).to(batch.lane_attr.dtype)
        lanes_local, sel_mask, sel_attr = nearest_lanes(lanes, lane_mask, lane_attr, origin, yaw,
                                                        self.lanes_per_agent)
        lane_feat, lane_feat_mask = self.map(lanes_local, sel_attr, sel_mask)
        x = self.agent(past_local, past_valid, lane_feat, lane_feat_mask, lanes_local)
        x = x + self.type_embed(batch.agent_type.clamp(min=0))
        h0 = self.gnn(x, origin, yaw, agent_mask)
        disp = step_displacements(past_local, past_valid)[:, :, -1]  # [B, A, 2]
        return {"h0": h0, "origin": origin, "yaw": yaw, "last_disp": disp,
                "past_local": past_local}
