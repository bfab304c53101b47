"""The language decoder's fast paths against the plain computation they replace.

:class:`nlcap.model.decoder.LanguageContext` (``fast = True``) encodes the description once,
re-encodes at each step only the rows that name an agent and only from their first agent
token on (from the cached LSTM state before it), with block-diagonally packed LSTM weights;
``fast = False`` re-runs the plain token LSTM over every row and token at every step (the
model's definition). Both must give the same outputs and gradients up to float rounding,
for agent tokens at every position (first valid token included), several agent tokens,
empty and all-``<pad>`` descriptions, holes, content after ``<eos>``, descriptions of every
length and padded agent slots.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nlcap.data import collate
from nlcap.model import NlcapConfig, NlcapModel
from nlcap.model.decoder import LanguageContext
from nlcap.vocab.base import SyntheticVocabulary

VOCAB = SyntheticVocabulary()
TP, TF, M = 6, 8, 10


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def reference(monkeypatch):
    """Call to switch the language decoder to its plain computation (undone after the test),
    and to sample a sentence for every row, fixed descriptions included."""
    def plain():
        monkeypatch.setattr(LanguageContext, "fast", False)
        monkeypatch.setattr(NlcapModel, "skip_fixed_sampling", False)
    return plain


def ids(*words, bos=True, eos=True) -> list[int]:
    out = ([VOCAB.bos_id] if bos else []) + [VOCAB.stoi.get(w, w) for w in words] + \
        ([VOCAB.eos_id] if eos else [])
    return (out + [VOCAB.pad_id] * M)[:M]


PAD = VOCAB.pad_id
#: descriptions per agent slot, 4 slots per scene (slots beyond a scene's agents are padded)
DESCRIPTIONS = [
    [ids("Follow", "Agent#2"), ids("Agent#1"), ids(), ids("TurnLeft")],
    [ids("TurnLeft", "Follow", "Agent#3", "Yield", "Agent#1", "Stop"), [PAD] * M,
     ids("Agent#2", "Stop", bos=False),  # an agent token as the first valid token
     ids("Yield", "Agent#4")],
    [ids("Follow", "Agent#2", "Agent#3", "Agent#1", "Follow", "Agent#2", "Agent#4", "Agent#1",
         "Agent#3", eos=False)[:M],  # no <eos>, full length, agent tokens throughout
     [VOCAB.bos_id, PAD, VOCAB.stoi["Follow"], PAD, VOCAB.stoi["Agent#1"], VOCAB.eos_id]
     + [PAD] * 4,  # holes
     ids("Stop") [:3] + [VOCAB.stoi["Agent#1"], VOCAB.stoi["Follow"]] + [PAD] * 5,  # after <eos>
     ids("SlowDown", "Stop", "Follow", "Agent#1")],
    [ids("MoveFast"), ids("Follow", "Agent#1"), ids("LaneKeep", "Yield", "Agent#2"),
     ids("Stop")],
]


def scene(i: int, n_agents: int):
    from nlcap.scene import Lane, Scene

    rng = np.random.default_rng(i)
    t = TP + TF
    pos = np.cumsum(rng.normal(0.6, 0.3, (n_agents, t, 2)), axis=1) + \
        rng.normal(0, 6, (n_agents, 1, 2))
    d = np.diff(pos, axis=1)
    head = np.concatenate([np.arctan2(d[:, :1, 1], d[:, :1, 0]),
                           np.arctan2(d[..., 1], d[..., 0])], 1)
    lanes = tuple(Lane(f"l{k}", np.stack([np.linspace(-30, 30, 6), np.full(6, 3.5 * k)], -1))
                  for k in range(3))
    return Scene(scenario_id=f"s{i}", source="test", dt=0.1, n_past=TP,
                 track_ids=tuple(f"v{k}" for k in range(n_agents)),
                 agent_types=("vehicle",) * n_agents, positions=pos.astype(np.float32),
                 heading=head, velocity=np.zeros((n_agents, t, 2), np.float32),
                 valid=np.ones((n_agents, t), bool), lanes=lanes)


def config(variant: str = "ours", **kw) -> NlcapConfig:
    base = {"future_steps": TF, "past_steps": TP, "max_lanes": 4, "lane_points": 6,
            "lanes_per_agent": 3, "map_dim": 8, "map_heads": 2, "agent_hidden": 8,
            "agent_out": 8, "gnn_layers": 1, "noise_dim": 4, "decoder_hidden": 8,
            "discriminator_hidden": 8, "attention_hidden": 4, "dropout": 0.0, "n_samples": 3,
            "max_tokens": M}
    base.update(kw)
    return NlcapConfig.for_vocabulary(VOCAB, variant, **base)


def model(variant: str = "ours", **kw) -> NlcapModel:
    torch.manual_seed(0)
    m = NlcapModel(config(variant, **kw), vocab=VOCAB)
    with torch.no_grad():  # every parameter random (some start at zero, e.g. output biases)
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.3)
    return m


@pytest.fixture(scope="module")
def batch():
    n_agents = [4, 3, 4, 2]  # scenes 1 and 3 have padded slots (with descriptions in them)
    scenes = [scene(i, n) for i, n in enumerate(n_agents)]
    return collate(scenes, config().batch_config(), [np.array(d) for d in DESCRIPTIONS])


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


def close(a, b, what, atol=1e-5, rtol=1e-4):
    assert a.shape == b.shape, what
    assert torch.allclose(a, b, atol=atol, rtol=rtol), \
        f"{what}: max abs diff {float((a - b).abs().max()):.3g}"


def outputs(m, batch, **kw):
    with torch.no_grad():
        o = m(batch, 3, generator=gen(), **kw)
    return o


def test_descriptions_cover_the_cases(batch):
    tok = batch.tokens
    agent = torch.isin(tok, torch.tensor(VOCAB.agent_token_ids))
    from nlcap.model.sentence import description_mask

    readable = description_mask(tok, VOCAB.pad_id, VOCAB.eos_id) & batch.agent_mask.unsqueeze(-1)
    # first agent token at many compacted positions (0 = first valid token)
    comp = torch.cumsum(readable.long(), -1) - 1
    first = {int(comp[b, a][agent[b, a] & readable[b, a]].min())
             for b in range(tok.shape[0]) for a in range(tok.shape[1])
             if bool((agent[b, a] & readable[b, a]).any())}
    assert {0, 1, 2, 3, 4} <= first
    lengths = set(readable.sum(-1)[batch.agent_mask].tolist())
    assert {0, 2, 3, 4, 6, 8, 10} <= lengths
    assert bool((~batch.agent_mask).any())


@pytest.mark.parametrize("variant", ["ours", "ours_no_agent_attention", "ours_no_attention"])
def test_fixed_descriptions_same_outputs(variant, batch, reference):
    m = model(variant).eval()
    fast = outputs(m, batch, descriptions=batch.tokens)
    reference()
    ref = outputs(m, batch, descriptions=batch.tokens)
    close(fast.trajectories, ref.trajectories, "trajectories")
    close(fast.token_attention, ref.token_attention, "token attention", atol=1e-6)
    if ref.agent_attention is not None:
        close(fast.agent_attention, ref.agent_attention, "agent attention", atol=1e-6)


def test_agent_attention_without_token_attention(batch, reference):
    m = model("ours", token_attention=False, agent_attention=True).eval()
    fast = outputs(m, batch, descriptions=batch.tokens)
    reference()
    ref = outputs(m, batch, descriptions=batch.tokens)
    close(fast.trajectories, ref.trajectories, "trajectories")


def test_sampled_descriptions_same_outputs(batch, reference):
    m = model().eval()
    fast = outputs(m, batch)
    reference()
    ref = outputs(m, batch)
    assert torch.equal(fast.token_ids, ref.token_ids)
    close(fast.trajectories, ref.trajectories, "trajectories")
    close(fast.token_attention, ref.token_attention, "token attention", atol=1e-6)


def grads(m, batch, **kw):
    m.train()
    m.zero_grad()
    lo = m.compute_losses(batch, 3, generator=gen(3), **kw)
    lo.total.backward()
    return lo.total.detach(), {k: p.grad.clone() for k, p in m.named_parameters()
                               if p.grad is not None}


@pytest.mark.parametrize("teacher", [0.0, 1.0])
def test_training_losses_and_gradients_match(teacher, batch, reference):
    """The generator's losses and every parameter's gradient; teacher=1 decodes the batch's
    descriptions, teacher=0 the sampled ones (gradient through the straight-through
    one-hots into the sentence generator)."""
    m = model(teacher_forcing=teacher)
    loss, g = grads(m, batch)
    reference()
    loss_ref, g_ref = grads(m, batch)
    close(loss, loss_ref, "loss")
    assert g.keys() == g_ref.keys()
    assert any(k.startswith("decoder.context.token_encoder") for k in g)
    assert any(k.startswith("decoder.context.agent_") for k in g)
    for k in g:
        scale = float(g_ref[k].abs().max())
        close(g[k], g_ref[k], f"gradient of {k}", atol=1e-5 * max(1.0, scale))


@pytest.mark.parametrize("teacher,drop", [(1.0, 0.0), (0.5, 0.3), (0.0, 1.0), (0.8, 0.0)])
def test_skipping_the_sample_of_fixed_descriptions_is_exact(teacher, drop, batch, monkeypatch):
    """Under teacher forcing only the rows without a fixed description are sampled (their
    Gumbel noise is the one a full sample gives them): the same sentences, losses and
    gradients as sampling every row; (0, 1): every row fixed, none sampled."""
    m = model(teacher_forcing=teacher, description_dropout=drop)
    loss, g = grads(m, batch)
    out = m.compute_losses(batch, 3, generator=gen(3)).output
    monkeypatch.setattr(NlcapModel, "skip_fixed_sampling", False)
    loss_ref, g_ref = grads(m, batch)
    ref = m.compute_losses(batch, 3, generator=gen(3)).output
    assert torch.equal(out.token_ids, ref.token_ids)
    close(out.token_logits, ref.token_logits, "logits")
    close(out.trajectories, ref.trajectories, "trajectories")
    close(loss, loss_ref, "loss")
    assert g.keys() == g_ref.keys()
    assert any(k.startswith("sentence.") for k in g)
    for k in g:
        scale = float(g_ref[k].abs().max())
        close(g[k], g_ref[k], f"gradient of {k}", atol=1e-5 * max(1.0, scale))


@pytest.mark.parametrize("embed,hidden", [(4, 4), (3, 5), (16, 16)])
def test_language_context_direct(embed, hidden, reference):
    """start/step on random inputs (packing factors 4, 3 and 1; 37 x 3 rows: not a multiple
    of the factor): contexts and weights over several steps, and gradients of all inputs
    and parameters."""
    torch.manual_seed(1)
    g, a, m, hd = 37, 3, 7, 6
    ctx = LanguageContext(embed, hidden, hd, 4, dropout=0.0)
    emb = torch.randn(g, a, m, embed, requires_grad=True)
    mask = torch.rand(g, a, m) < 0.7
    mask[0] = False  # rows with nothing to read
    is_agent = torch.rand(g, a, m) < 0.3
    agent_mask = torch.rand(g, a) < 0.8
    agent_mask[:, 0] = True
    hs = [torch.randn(g, a, hd, requires_grad=True) for _ in range(4)]
    wc = torch.randn(g, a, hidden)

    def run():
        st = ctx.start(emb, mask, is_agent, agent_mask)
        res = [ctx.step(st, h, agent_mask) for h in hs]
        loss = sum((c * wc).sum() + (w * torch.arange(w.shape[-1])).sum() for c, w in res)
        ctx.zero_grad()
        for t in [emb] + hs:
            t.grad = None
        loss.backward()
        return ([c.detach() for c, _ in res], [ctx.uncompact(st, w.detach(), 2) for _, w in res],
                [emb.grad.clone()] + [h.grad.clone() for h in hs],
                [p.grad.clone() for p in ctx.parameters()])

    with torch.no_grad():
        assert ctx.pack_weights(emb.device)["k"] == max(1, 16 // max(embed, hidden))
    fast = run()
    reference()
    ref = run()
    for what, xs, ys in zip(("context", "weights", "input gradient", "parameter gradient"),
                            fast, ref):
        for x, y in zip(xs, ys):
            close(x, y, what, atol=1e-5 * max(1.0, float(y.abs().max())))


def plain_map_encoder(enc, lanes_local, lane_attr, lane_mask):
    """MapEncoder.forward written the plain way: segment layer on [start, end, attributes],
    second layer on [h, max h] per segment, ReLU, max over segments, nn.MultiheadAttention."""
    b, a, k, p, _ = lanes_local.shape
    x = lanes_local / enc.scale
    seg = torch.cat([x[..., :-1, :], x[..., 1:, :],
                     lane_attr.unsqueeze(-2).expand(b, a, k, p - 1, lane_attr.shape[-1])], -1)
    h = torch.relu(enc.seg1(seg))
    w2 = torch.cat([enc.seg2.weight, enc.seg2_pool.weight], 1)  # W [h, max h]
    hh = torch.cat([h, h.amax(-2, keepdim=True).expand_as(h)], -1)
    lane = torch.relu(hh @ w2.T + enc.seg2.bias).amax(-2) * lane_mask.unsqueeze(-1)
    lane = torch.cat([enc.null.expand(b, a, 1, enc.dim), lane], dim=2)
    mask = torch.cat([torch.ones_like(lane_mask[..., :1]), lane_mask], dim=-1)
    flat = lane.reshape(b * a, k + 1, enc.dim)
    out, _ = enc.attn(flat, flat, flat, key_padding_mask=~mask.reshape(b * a, k + 1),
                      need_weights=False)
    out = enc.norm(flat + out).reshape(b, a, k + 1, enc.dim)
    return out * mask.unsqueeze(-1), mask


@pytest.mark.parametrize("chunk", [2048, 7])
def test_map_encoder_matches_the_plain_computation(chunk):
    from nlcap.model.encoder import MapEncoder

    torch.manual_seed(2)
    enc = MapEncoder(dim=8, attr_dim=4, heads=2)
    enc.chunk_lanes = chunk  # 30 lanes: one pass, or five passes (the last one short)
    lanes = (torch.randn(3, 2, 5, 6, 2) * 20).requires_grad_(True)
    attr = torch.randn(3, 2, 5, 4)
    mask = torch.rand(3, 2, 5) < 0.7
    mask[0, 0] = False  # an agent with no lane at all
    res = []
    for f in (enc, lambda *x: plain_map_encoder(enc, *x)):
        enc.zero_grad()
        lanes.grad = None
        out, _ = f(lanes, attr, mask)
        (out * torch.linspace(-1, 1, out.shape[-1])).sum().backward()
        res.append([out.detach(), lanes.grad.clone()] + [p.grad.clone() for p in enc.parameters()])
    for x, y in zip(*res):
        close(x, y, "map encoder output/gradient", atol=1e-5 * max(1.0, float(y.abs().max())))


def test_discriminator_step_loop_matches_the_fused_lstm():
    """Under autograd the discriminator steps its LSTM with the LSTMCell kernel; the plain
    computation runs nn.LSTM over the past and then over each future from its last state."""
    from nlcap.model.discriminator import TrajectoryDiscriminator

    torch.manual_seed(3)
    d = TrajectoryDiscriminator(hidden=8)
    r, k, tp, tf = 5, 3, 4, 6
    past = torch.randn(r, tp, 2) * 5
    pv = torch.rand(r, tp) < 0.8
    fut = (torch.randn(r, k, tf, 2) * 5).requires_grad_(True)
    fv = torch.rand(r, tf) < 0.8

    def plain():
        _, (h, c) = d.lstm(d._features(past, pv, None, None))
        last = past[:, -1] * pv[:, -1:].to(past.dtype)
        x = d._features(fut, fv.unsqueeze(1).expand(r, k, tf), last.unsqueeze(1),
                        pv[:, -1:].expand(r, k))
        def rep(s):
            return s.unsqueeze(2).expand(1, r, k, s.shape[-1]).reshape(1, r * k, -1)

        out, _ = d.lstm(x.reshape(r * k, tf, -1), (rep(h).contiguous(), rep(c).contiguous()))
        return d.head(out[:, -1]).reshape(r, k)

    res = []
    for f in (lambda: d(past, pv, fut, fv), plain):
        d.zero_grad()
        fut.grad = None
        logits = f()
        (logits * torch.arange(k)).sum().backward()
        res.append([logits.detach(), fut.grad.clone()] + [p.grad.clone() for p in d.parameters()])
    for x, y in zip(*res):
        close(x, y, "discriminator logits/gradient", atol=1e-5 * max(1.0, float(y.abs().max())))
    with torch.no_grad():  # the fused kernel without autograd
        close(d(past, pv, fut, fv), res[0][0], "discriminator logits without autograd")


@pytest.mark.parametrize("grad", [True, False])
def test_sentence_sampling_matches_the_module_lstm(grad):
    """SentenceGenerator.sample steps its LSTM through torch.lstm / torch.lstm_cell; the plain
    computation calls the nn.LSTM module one step at a time."""
    from nlcap.model.sentence import SentenceGenerator, gumbel_sample

    torch.manual_seed(4)
    sg = SentenceGenerator(6, 8, 3, VOCAB.size, M, bos_id=VOCAB.bos_id, pad_id=VOCAB.pad_id,
                           forbid=(VOCAB.unk_id,))
    h0, z = torch.randn(11, 6), torch.randn(11, 3)

    def plain():
        x = torch.cat([sg.embed_in(h0), z], dim=-1)
        state = (x.new_zeros(1, 11, 8), x.new_zeros(1, 11, 8))
        prev = x.new_zeros(11, 8)
        gen_ = gen(7)
        out = []
        for t in range(M):
            o, state = sg.lstm(torch.cat([x, prev], dim=-1).unsqueeze(1), state)
            lg = sg._constrain(sg.out(sg.drop(o[:, 0])), t)
            ids, hot = gumbel_sample(lg, 0.7, generator=gen_)
            prev = sg.token_in(ids) if hot is None else hot @ sg.token_in.weight
            out.append((lg, ids, hot))
        return [torch.stack([o[i] for o in out], 1) if out[0][i] is not None else None
                for i in range(3)]

    res = []
    for f in (lambda: list(sg.sample(h0, z, 0.7, generator=gen(7))), plain):
        sg.zero_grad()
        with torch.set_grad_enabled(grad):
            lg, ids, hot = f()
        if grad:
            (lg.sum() + (hot * torch.arange(VOCAB.size)).sum()).backward()
        res.append((lg.detach(), ids, [p.grad.clone() for p in sg.parameters()
                                       if p.grad is not None]))
    assert torch.equal(res[0][1], res[1][1])
    close(res[0][0], res[1][0], "logits")
    assert len(res[0][2]) == len(res[1][2]) == (len(list(sg.parameters())) if grad else 0)
    for x, y in zip(res[0][2], res[1][2]):
        close(x, y, "generator gradient", atol=1e-5 * max(1.0, float(y.abs().max())))


@pytest.mark.parametrize("trim", [0, 3])
def test_uncompact_restores_the_token_order(trim):
    """Both branches (gather with the inverse permutation when no token position was cut,
    scatter when some were) put every compacted weight back at its token's position."""
    torch.manual_seed(5)
    g, a, t, m = 4, 3, 5, 7
    order = torch.argsort(torch.rand(g, a, m), dim=-1)[..., :m - trim]
    x = torch.rand(g, a, t, m - trim)
    st = {"order": order, "m": m}
    out = LanguageContext.uncompact(st, x, dim=3)
    want = torch.zeros(g, a, t, m)
    for i in range(g):
        for j in range(a):
            for k in range(m - trim):
                want[i, j, :, order[i, j, k]] = x[i, j, :, k]
    assert torch.equal(out, want)
    w = torch.rand(g, a, m - trim, a)  # the agent-attention layout, token axis 2
    out = LanguageContext.uncompact(st, w, dim=2)
    assert torch.equal(out.gather(2, order.unsqueeze(-1).expand_as(w)), w)
    if trim:
        kept = torch.zeros(g, a, m, dtype=torch.bool).scatter_(2, order, True)
        assert (out[~kept] == 0).all()
    # the order kept (valid tokens first already): the cut positions come back as zeros
    st = {"order": torch.arange(m - trim).expand(g, a, m - trim), "m": m, "identity": True}
    out = LanguageContext.uncompact(st, x, dim=3)
    assert torch.equal(out[..., :m - trim], x) and (out[..., m - trim:] == 0).all()
    out = LanguageContext.uncompact(st, w, dim=2)
    assert torch.equal(out[:, :, :m - trim], w) and (out[:, :, m - trim:] == 0).all()


def test_masked_softmax_matches_the_written_out_definition():
    """Same values and gradients as the written-out definition, also with huge scores on
    masked entries and rows with nothing valid; NaN or inf in masked entries never leaks."""
    from nlcap.model.encoder import NEG, masked_softmax, prepare_mask

    torch.manual_seed(6)
    s = (torch.randn(50, 9) * 30).requires_grad_(True)
    mask = torch.rand(50, 9) < 0.6
    mask[:3] = False
    with torch.no_grad():
        s[~mask] += 1e6  # masked entries far above the valid ones

    def plain(scores, m):
        top = scores.masked_fill(~m, NEG).amax(dim=-1, keepdim=True)
        top = torch.where(top > NEG / 2, top, torch.zeros_like(top)).detach()
        x = (scores - top).masked_fill(~m, 0.0).clamp(min=-80.0)
        e = torch.exp(x) * m.to(scores.dtype)
        return e / e.sum(dim=-1, keepdim=True).clamp_min(1e-30)

    wt = torch.randn(50, 9)
    res = []
    for f in (lambda: masked_softmax(s, mask), lambda: masked_softmax(s, prepare_mask(mask)),
              lambda: plain(s, mask)):
        s.grad = None
        y = f()
        (y * wt).sum().backward()
        res.append((y.detach(), s.grad.clone()))
    for y, g in res[:2]:
        assert torch.equal(y, res[2][0]) and torch.equal(g, res[2][1])
    assert (res[2][0][:3] == 0).all() and torch.isfinite(res[2][1]).all()
    bad = torch.tensor([[1.0, float("nan"), 2.0, float("inf"), -float("inf")]])
    keep = torch.tensor([[True, False, True, False, False]])
    y = masked_softmax(bad, keep)
    assert torch.isfinite(y).all() and y[0, 1] == 0 and y[0, 3] == 0
    assert torch.allclose(y[0, [0, 2]], torch.softmax(torch.tensor([1.0, 2.0]), 0))
