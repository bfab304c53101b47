"""The language-conditioned trajectory decoder.

One rollout serves every variant: an LSTM cell per agent, started from ``h0`` and the
sample's noise, reads at each future step its own state (position and displacement in its
frame) and a *context* vector produced by a pluggable module from all agents' previous
hidden states ``h_{t-1}``:

- :class:`LanguageContext` (``ours`` and its ablations): the description's tokens are
  embedded; tokens that name an agent (``Agent#k``) are replaced by
  ``W softmax(MLP(y)) . h_{t-1}^A`` (agent attention over the selected agents' decoder
  states, padded slots excluded); an LSTM token encoder is re-run over the tokens each step;
  Luong ("general") attention with the agent's ``h_{t-1}`` over the encoded tokens gives the
  context ``c'_t`` (``<pad>`` and everything after the first ``<eos>`` are masked).
  Without token attention the context is the token encoder's output at the last valid token.
- :class:`nlcap.model.baselines.AgentMHAContext` (``mha``) and
  :class:`nlcap.model.baselines.NoContext` (``lstm``).

Tensor layout inside the rollout: G = B * N groups (scene x sample), each with A agent
slots, so that an agent can attend to the other agents *of the same sample*.
"""

from __future__ import annotations

import torch
from torch import nn

from .encoder import lstm_seq, lstm_step, lstm_weights, masked_softmax, prepare_mask


class TokenEmbedding(nn.Module):
    """Token ids or (straight-through) one-hots ``[..., V]`` -> embeddings ``[..., D]``.

    With ``pretrained_dim > 0`` the table has that width (e.g. GloVe 50-d), is frozen when
    ``freeze`` is set, and a linear map takes it to ``dim``. One-hots are multiplied with
    the table (``onehot @ embedding.weight``) so that gradient reaches whoever made them.
    """

    def __init__(self, vocab_size: int, dim: int, pad_id: int = 0, pretrained_dim: int = 0,
                 freeze: bool = True):
        super().__init__()
        width = pretrained_dim or dim
        self.embed = nn.Embedding(vocab_size, width, padding_idx=pad_id)
        self.proj = nn.Linear(width, dim) if pretrained_dim else None
        if pretrained_dim and freeze:
            self.embed.weight.requires_grad_(False)

    def load_pretrained(self, matrix) -> None:
        """Copy a ``[V, pretrained_dim]`` matrix (numpy, torch, or an object with a
        ``.matrix`` such as :class:`nlcap.vocab.embeddings.EmbeddingMatrix`) into the table."""
        matrix = getattr(matrix, "matrix", matrix)
        w = torch.as_tensor(matrix, dtype=self.embed.weight.dtype)
        if tuple(w.shape) != tuple(self.embed.weight.shape):
            raise ValueError(f"pretrained embeddings have shape {tuple(w.shape)}, the model's "
                             f"table is {tuple(self.embed.weight.shape)} (vocabulary size x width)")
        if not torch.isfinite(w).all():
            raise ValueError("pretrained embeddings contain NaN or infinite values")
        with torch.no_grad():
            self.embed.weight.copy_(w)

    def forward(self, ids: torch.Tensor | None = None,
                onehot: torch.Tensor | None = None) -> torch.Tensor:
        e = onehot @ self.embed.weight if onehot is not None else self.embed(ids)
        return self.proj(e) if self.proj is not None else e


class LanguageContext(nn.Module):
    """Agent attention + LSTM token encoder + Luong token attention (see module docs).

    ``start`` takes embeddings ``[G, A, M, E]``, the token mask ``[G, A, M]``, which tokens
    name agents ``[G, A, M]`` and the agent mask ``[G, A]``; ``step`` takes
    ``h_prev [G, A, H]`` and returns the context ``[G, A, C]`` and the token-attention
    weights ``[G, A, M']`` (in compacted token order; :meth:`uncompact` restores it).

    Valid tokens are moved to the front (stable) before encoding, so a masked token never
    feeds the LSTM that encodes a valid one, and the token axis is cut after the longest
    description (M' <= M). Exact shortcuts (``fast``; False runs the plain computation, the
    reference the tests compare against): the encoding is computed once in ``start``; at
    each step only the rows (agent x sample) whose description names an agent are
    re-encoded, and only from their first agent token on, starting from the LSTM state
    the (unchanging) tokens before it leave (cached in ``start``); every LSTM runs with
    the block-diagonal packing of :meth:`pack_weights`.
    """

    #: False: re-encode every row over all its tokens at every step with the plain LSTM
    #: (the definition; for tests and benchmarks)
    fast: bool = True

    def __init__(self, embed_dim: int, token_hidden: int, decoder_hidden: int, max_agents: int,
                 attention_hidden: int = 4, dropout: float = 0.2, token_attention: bool = True,
                 agent_attention: bool = True):
        super().__init__()
        self.token_attention, self.agent_attention = token_attention, agent_attention
        self.max_agents = max_agents
        self.token_encoder = nn.LSTM(embed_dim, token_hidden, batch_first=True)
        if agent_attention:
            self.agent_mlp = nn.Sequential(nn.Linear(embed_dim, attention_hidden), nn.ReLU(),
                                           nn.Dropout(dropout),
                                           nn.Linear(attention_hidden, max_agents))
            self.agent_proj = nn.Linear(decoder_hidden, embed_dim)
        if token_attention:
            self.score = nn.Linear(decoder_hidden, token_hidden, bias=False)
        self.out_dim = token_hidden

    # ------------------------------------------------------------------ token LSTM
    def pack_weights(self, device: torch.device) -> dict:
        """Weights for :meth:`run` and :meth:`encode`: the token LSTM's, laid out
        block-diagonally for ``k`` sequences per LSTM row (identical results: the
        off-diagonal blocks are exact zeros; on CPU several times faster for the tiny hidden
        sizes used here). ``k`` is 1 (the weights themselves) off CPU or where the sizes are
        already large."""
        lstm = self.token_encoder
        h, e = lstm.hidden_size, lstm.input_size
        k = max(1, 16 // max(h, e))
        params = lstm_weights(lstm)
        if device.type != "cpu" or k <= 1:
            return {"k": 1, "weights": params}
        eye = torch.eye(k, dtype=lstm.weight_hh_l0.dtype, device=device)

        def blk(w, cols):  # [4H, cols] -> [4 * k * H, k * cols], gates grouped by type
            return torch.einsum("quc,jl->qjulc", w.reshape(4, h, cols), eye).reshape(
                4 * k * h, k * cols)

        def tile(b):
            return b.reshape(4, 1, h).expand(4, k, h).reshape(-1)

        return {"k": k, "weights": [blk(params[0], e), blk(params[1], h), tile(params[2]),
                                    tile(params[3])]}

    def run(self, x: torch.Tensor, packed: dict,
            state: tuple[torch.Tensor, torch.Tensor] | None = None
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The token LSTM over ``x [L, R, E]`` (sequence first) from ``state`` (``h, c``,
        each ``[R, C]``; zeros if None) with ``packed`` weights: outputs ``[L, R, C]`` and
        the final ``h, c [R, C]``. R is padded to a multiple of k (the padding is cut)."""
        k = packed["k"]
        n, r, e = x.shape
        c = self.token_encoder.hidden_size
        pad = (-r) % k
        if pad:
            x = torch.cat([x, x.new_zeros(n, pad, e)], dim=1)
            if state is not None:
                state = tuple(torch.cat([s, s.new_zeros(pad, c)]) for s in state)
        rows = (r + pad) // k
        if state is None:
            z = x.new_zeros(1, rows, k * c)
            state = (z, z)
        else:
            state = tuple(s.reshape(1, rows, k * c) for s in state)
        out, h, cc = lstm_seq(x.reshape(n, rows, k * e), state, packed["weights"])
        out = out.reshape(n, r + pad, c)
        h, cc = h.reshape(r + pad, c), cc.reshape(r + pad, c)
        if pad:
            out, h, cc = out[:, :r], h[:r], cc[:r]
        return out, h, cc

    def encode(self, emb: torch.Tensor, packed: dict | None = None) -> torch.Tensor:
        """LSTM over ``[..., M, E]`` token embeddings -> ``[..., M, C]``; with ``packed``
        (from :meth:`pack_weights`) through :meth:`run`, else the plain ``nn.LSTM``."""
        shape = emb.shape
        x = emb.reshape(-1, shape[-2], shape[-1])
        if packed is None:
            out, _ = self.token_encoder(x)
        else:
            out = self.run(x.transpose(0, 1), packed)[0].transpose(0, 1)
        return out.reshape(shape[:-1] + (out.shape[-1],))

    # ------------------------------------------------------------------ rollout
    def start(self, emb: torch.Tensor, mask: torch.Tensor, is_agent: torch.Tensor,
              agent_mask: torch.Tensor) -> dict:
        g, a, m, _ = emb.shape
        if a > self.max_agents:
            raise ValueError(f"batch has {a} agent slots, the model was built for {self.max_agents}")
        length = mask.sum(-1)
        # positions past the longest description are masked everywhere: drop them (exact)
        mm = max(int(length.max()), 1)
        pos = torch.arange(m, device=mask.device)
        # the usual layout (<bos> words <eos> <pad>...) has its valid tokens first already
        identity = bool((mask == (pos < length.unsqueeze(-1))).all())
        if identity:
            order = pos[:mm].expand(g, a, mm)
            mask_c, emb_c, agent_c = mask[..., :mm], emb[..., :mm, :], is_agent[..., :mm]
        else:
            order = torch.argsort((~mask).to(torch.int8), dim=-1, stable=True)[..., :mm]
            mask_c = torch.gather(mask, -1, order)
            emb_c = torch.gather(emb, 2, order.unsqueeze(-1).expand(g, a, mm, emb.shape[-1]))
            agent_c = torch.gather(is_agent, -1, order)
        emb_c = emb_c * mask_c.unsqueeze(-1).to(emb.dtype)
        agent_c = agent_c & mask_c
        fast = self.fast
        packed = self.pack_weights(emb.device) if fast else None
        st = {"order": order, "identity": identity, "m": m, "mask": mask_c, "emb": emb_c,
              "agent": agent_c, "length": mask_c.sum(-1), "w_agent": None, "packed": packed,
              "dyn": None,
              "softmax_mask": prepare_mask(mask_c.reshape(g * a, mm), emb.dtype)}
        st["enc"] = self.encode(emb_c, packed)
        if self.agent_attention and bool(agent_c.any()):
            logits = self.agent_mlp(emb_c)[..., :a]  # [G, A, M, A]
            w = masked_softmax(logits, agent_mask[:, None, None, :])
            st["w_agent"] = w * agent_c.unsqueeze(-1).to(w.dtype)
            if fast:
                st["dyn"] = self._suffixes(st)
        # the projections of h_{t-1} that step needs, as one matrix: [agent_proj | score]
        ws, bs = [], []
        if st["w_agent"] is not None:
            ws.append(self.agent_proj.weight)
            bs.append(self.agent_proj.bias)
        if self.token_attention:
            ws.append(self.score.weight)
            bs.append(self.score.weight.new_zeros(self.out_dim))
        st["proj"] = (torch.cat(bs), torch.cat(ws).t()) if ws else None
        return st

    def _suffixes(self, st: dict) -> dict:
        """What :meth:`step` needs to re-encode the rows that name an agent from their first
        agent token on. Rows (agent x sample) are sorted by suffix length (longest first)
        and padded to a multiple of the packing factor with empty rows; ``emb [S, R, E]`` is
        each suffix's embeddings (zeros past the suffix; the agent tokens' are replaced at
        each step); the K agent tokens are at ``tok [K]`` in ``emb`` flattened to
        ``[S * R, E]``, their agent-attention weights are ``tok_w [K, 1, A]`` and
        ``tok_rows [K * A]`` are the decoder rows (agent x sample) of each token's group;
        ``h, c [R, C]`` is the LSTM state before the first agent token, ``dest [S * R]``
        where each output lands in the flattened ``[G * A * M' + 1, C]`` encoding (the last
        row takes the padding) and ``enc`` that encoding with the unchanging outputs in
        place."""
        emb_c, agent_c, w_agent, packed = st["emb"], st["agent"], st["w_agent"], st["packed"]
        g, a, mm, e = emb_c.shape
        r, dev = g * a, emb_c.device
        agent_f = agent_c.reshape(r, mm)
        rows = agent_f.any(-1).nonzero().squeeze(-1)
        p0 = agent_f.index_select(0, rows).to(torch.int8).argmax(-1)  # first agent token
        s = st["length"].reshape(r).index_select(0, rows) - p0  # suffix lengths (>= 1)
        srt = torch.argsort(s, descending=True, stable=True)
        rows, p0, s = rows[srt], p0[srt], s[srt]
        n = int(s[0])
        j = torch.arange(n, device=dev).unsqueeze(1)
        valid = j < s  # [S, R]
        flat = rows * mm + (p0 + j).clamp(max=mm - 1)  # [S, R] into [G * A * M']
        x = emb_c.reshape(r * mm, e)[flat] * valid.unsqueeze(-1).to(emb_c.dtype)
        dest = torch.where(valid, flat, torch.full_like(flat, r * mm))
        k, c = packed["k"], self.token_encoder.hidden_size
        pad = (-rows.numel()) % k
        if pad:
            x = torch.cat([x, x.new_zeros(n, pad, e)], dim=1)
            dest = torch.cat([dest, dest.new_full((n, pad), r * mm)], dim=1)
        rp = rows.numel() + pad
        tj, ti = (valid & agent_f.reshape(-1)[flat]).nonzero(as_tuple=True)  # agent tokens
        src = flat[tj, ti]
        tok_w = w_agent.reshape(r * mm, 1, a).index_select(0, src)
        # the decoder-state rows (agent x sample) of each token's group
        tok_rows = torch.div(src, a * mm, rounding_mode="floor").unsqueeze(1) * a + \
            torch.arange(a, device=dev)
        h = x.new_zeros(rp, c)
        cc = x.new_zeros(rp, c)
        seqs = emb_c.reshape(r, mm, e)
        for p in torch.unique(p0).tolist():  # the state before the first agent token
            if p == 0:
                continue
            sel = (p0 == p).nonzero().squeeze(-1)
            _, hb, cb = self.run(seqs[rows[sel], :p].transpose(0, 1), packed)
            h, cc = h.index_copy(0, sel, hb), cc.index_copy(0, sel, cb)
        enc = torch.cat([st["enc"].reshape(r * mm, -1), x.new_zeros(1, c)])
        return {"emb": x.reshape(n * rp, e), "shape": (n, rp, e), "tok": tj * rp + ti,
                "tok_rows": tok_rows.reshape(-1), "tok_w": tok_w, "h": h, "c": cc,
                "dest": dest.reshape(-1), "enc": enc}

    def step(self, st: dict, h_prev: torch.Tensor, agent_mask: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor]:
        g, a, hs = h_prev.shape
        enc = st["enc"]
        c = enc.shape[-1]
        r, mm = g * a, enc.shape[2]
        proj = None
        if st["proj"] is not None:
            proj = torch.addmm(st["proj"][0], h_prev.reshape(r, hs), st["proj"][1])
        if st["w_agent"] is not None:
            # y'_m = W (sum_k w_mk h_{t-1}^k) + b = sum_k w_mk (W h_{t-1}^k + b) for agent
            # tokens (their weights sum to 1): project first, then mix
            e = st["emb"].shape[-1]
            hp = proj[:, :e]  # [G * A, E]
            d = st["dyn"]
            if d is not None:
                hk = hp.index_select(0, d["tok_rows"]).reshape(-1, a, e)
                # [K, E]; under autograd multiply-and-sum has the faster backward
                mix = (d["tok_w"].transpose(1, 2) * hk).sum(1) if torch.is_grad_enabled() \
                    else torch.bmm(d["tok_w"], hk).squeeze(1)
                x = d["emb"].index_copy(0, d["tok"], mix).reshape(d["shape"])
                out = self.run(x, st["packed"], (d["h"], d["c"]))[0]
                enc = d["enc"].index_copy(0, d["dest"], out.reshape(-1, c))[:-1]
            else:
                mix = torch.bmm(st["w_agent"].reshape(g, -1, a), hp.reshape(g, a, e))
                emb = torch.where(st["agent"].unsqueeze(-1), mix.reshape(st["emb"].shape),
                                  st["emb"])
                enc = self.encode(emb)
        enc = enc.reshape(r, mm, c)
        if self.token_attention:
            q = proj[:, -c:]  # [G * A, C]
            scores = torch.bmm(enc, q.unsqueeze(-1)).squeeze(-1)  # [G * A, M']
            alpha = masked_softmax(scores, st["softmax_mask"])
        else:
            length = st["length"].reshape(r)
            alpha = nn.functional.one_hot((length - 1).clamp(min=0), mm).to(enc.dtype)
            alpha = alpha * (length > 0).unsqueeze(-1).to(enc.dtype)
        if torch.is_grad_enabled():
            ctx = (alpha.unsqueeze(-1) * enc).sum(1)
        else:
            ctx = torch.bmm(alpha.unsqueeze(1), enc).squeeze(1)
        return ctx.reshape(g, a, c), alpha.reshape(g, a, mm)

    @staticmethod
    def uncompact(st: dict, x: torch.Tensor, dim: int) -> torch.Tensor:
        """Put the token dimension ``dim`` of ``x`` (compacted order) back in the original
        order. ``x`` has the shape of ``[G, A, ...]`` with the token axis at ``dim``."""
        order = st["order"]  # [G, A, M'] (M' <= M: trimmed)
        if st.get("identity"):  # compaction kept the order: only the cut positions are back
            cut = st["m"] - order.shape[-1]
            return nn.functional.pad(x, [0, 0] * (x.dim() - 1 - dim) + [0, cut]) if cut else x
        shape = list(order.shape[:2]) + [1] * (x.dim() - 2)
        shape[dim] = order.shape[-1]
        full = list(x.shape)
        full[dim] = st["m"]
        if order.shape[-1] == st["m"]:  # nothing trimmed: gather with the inverse permutation
            if "inverse" not in st:
                st["inverse"] = torch.argsort(order, dim=-1)
            return x.gather(dim, st["inverse"].reshape(shape).expand(full))
        idx = order.reshape(shape).expand_as(x)
        return x.new_zeros(full).scatter_(dim, idx, x)


class TrajectoryDecoder(nn.Module):
    """LSTM rollout of T future steps for every agent of every group, in agent frames.

    In: ``h0 [G, A, D]``, noise ``z [G, A, Z]``, last observed displacement
    ``v0 [G, A, 2]``, ``agent_mask [G, A]``, the context module and its ``start`` state.
    Out: positions ``[G, A, T, 2]`` in each agent's frame (relative to its t = 0 position)
    and the per-step context weights (list of T tensors, or None).

    Each step predicts the displacement as ``v0 + out(h_t)``: the untrained decoder starts
    near constant velocity.
    """

    def __init__(self, h0_dim: int, noise_dim: int, hidden: int, future_steps: int,
                 context: nn.Module, state_dim: int = 0, scale: float = 10.0):
        super().__init__()
        self.future_steps, self.scale = future_steps, scale
        self.context = context
        self.init_h = nn.Linear(h0_dim + noise_dim, hidden)
        # the state [x/s, y/s, dx, dy] enters the LSTM as is (its input projection is the
        # embedding), or through a ReLU layer of state_dim units when state_dim > 0
        self.state = nn.Sequential(nn.Linear(4, state_dim), nn.ReLU()) if state_dim else None
        # an nn.LSTM stepped one step at a time (see forward for the kernels)
        self.cell = nn.LSTM((state_dim or 4) + context.out_dim, hidden)
        self.out = nn.Linear(hidden, 2)
        with torch.no_grad():
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()

    def forward(self, h0: torch.Tensor, z: torch.Tensor, v0: torch.Tensor, agent_mask: torch.Tensor,
                ctx_state) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
        g, a, _ = h0.shape
        r, hsz = g * a, self.cell.hidden_size
        h = torch.tanh(self.init_h(torch.cat([h0, z], dim=-1))).reshape(r, hsz)
        c = torch.zeros_like(h)
        v0 = v0.reshape(r, 2)
        disp, pos = v0, torch.zeros_like(v0)
        vb = v0 + self.out.bias  # disp = v0 + out(h) = (v0 + b) + W h
        wout = self.out.weight.t()
        cell = lstm_weights(self.cell)  # stepped by lstm_step (it picks the faster kernel)
        out, weights = [], []
        for _ in range(self.future_steps):
            ctx, w = self.context.step(ctx_state, h.reshape(g, a, hsz), agent_mask)
            if self.state is None:
                x = torch.cat([pos / self.scale, disp, ctx.reshape(r, -1)], dim=-1)
            else:
                x = torch.cat([self.state(torch.cat([pos / self.scale, disp], -1)),
                               ctx.reshape(r, -1)], dim=-1)
            h, c = lstm_step(x, h, c, cell)
            disp = torch.addmm(vb, h, wout)
            pos = pos + disp
            out.append(pos)
            if w is not None:
                weights.append(w)
        traj = torch.stack(out, dim=1).reshape(g, a, self.future_steps, 2)
        return traj, (weights or None)
