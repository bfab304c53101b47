"""The predictor, its baselines and ablations (tiny configs, transformers-style tests)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from nlcap.data import collate
from nlcap.model import VARIANTS, NlcapConfig, NlcapModel, losses
from nlcap.model.encoder import agent_frames, masked_softmax
from nlcap.model.sentence import description_mask, gumbel_noise, gumbel_sample
from nlcap.scene import Lane, Scene, from_frame
from nlcap.vocab.base import SyntheticVocabulary

TP, TF = 8, 12
VOCAB = SyntheticVocabulary()


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny tensors: one intra-op thread is fastest, and on a shared machine two OpenMP
    threads per process can be 20x slower than one (spinning workers)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_config(variant: str = "ours", **kw) -> NlcapConfig:
    base = dict(future_steps=TF, past_steps=TP, max_lanes=6, lane_points=5, lanes_per_agent=4,
                map_dim=8, map_heads=2, agent_hidden=8, agent_out=8, gnn_layers=1, noise_dim=4,
                decoder_hidden=8, mha_heads=2, mha_head_dim=3,
                discriminator_hidden=8, attention_hidden=4, dropout=0.0, n_samples=3)
    base.update(kw)
    return NlcapConfig.for_vocabulary(VOCAB, variant, **base)


def tiny_model(variant: str = "ours", seed: int = 0, **kw) -> NlcapModel:
    torch.manual_seed(seed)
    return NlcapModel(tiny_config(variant, **kw), vocab=VOCAB).eval()


def drive(start, yaw0, speed, yaw_rate, n_steps, dt=0.1, turn_from=TP):
    """Positions ``[T, 2]`` of a car driving at ``speed`` that turns at ``yaw_rate`` (rad/s)
    from step ``turn_from`` on."""
    p = np.array(start, np.float64)
    yaw = float(yaw0)
    out = []
    for t in range(n_steps):
        if t >= turn_from:
            yaw += yaw_rate * dt
        p = p + speed * dt * np.array([np.cos(yaw), np.sin(yaw)])
        out.append(p.copy())
    return np.array(out, np.float32)


def scene(sid: str, rng: np.random.Generator, n_agents: int = 3, turn: float | None = None,
          lanes: bool = True) -> Scene:
    t = TP + TF
    pos = []
    for a in range(n_agents):
        rate = (turn if turn is not None else rng.choice([-0.4, 0.0, 0.4])) if a == 0 \
            else rng.uniform(-0.3, 0.3)
        start = (0.0, 0.0) if a == 0 else rng.normal(0, 8, 2)
        pos.append(drive(start, rng.uniform(-np.pi, np.pi), rng.uniform(3, 8), rate, t))
    pos = np.stack(pos)
    valid = np.ones((n_agents, t), bool)
    if n_agents > 2:
        valid[2, :3] = False  # agent 2 appears late in the past
        valid[2, -2:] = False  # and leaves before the end
    d = np.diff(pos, axis=1)
    heading = np.concatenate([np.arctan2(d[:, :1, 1], d[:, :1, 0]),
                              np.arctan2(d[..., 1], d[..., 0])], axis=1)
    ls = ()
    if lanes:
        ls = tuple(Lane(f"l{k}", np.stack([np.linspace(-40, 40, 7), np.full(7, 3.5 * k - 3.5)], -1),
                        is_intersection=k == 2, turn_direction="left" if k == 2 else "none")
                   for k in range(3))
    return Scene(scenario_id=sid, source="test", dt=0.1, n_past=TP,
                 track_ids=tuple(f"v{i}" for i in range(n_agents)),
                 agent_types=("vehicle",) * n_agents, positions=pos, heading=heading,
                 velocity=np.zeros_like(pos), valid=valid, lanes=ls)


def tokens_for(sc: Scene, words_per_slot) -> np.ndarray:
    return np.array([VOCAB.encode(w, max_len=10) for w in words_per_slot], np.int64)


@pytest.fixture(scope="module")
def scenes():
    rng = np.random.default_rng(0)
    return [scene("s0", rng, 3), scene("s1", rng, 2), scene("s2", rng, 1, lanes=False),
            scene("s3", rng, 4)]


@pytest.fixture(scope="module")
def batch(scenes):
    cfg = tiny_config().batch_config()
    toks = [tokens_for(scenes[0], [["TurnLeft", "Follow", "Agent#2"], ["Yield", "Agent#1"],
                                   ["Stop"]]),
            None,
            tokens_for(scenes[2], [["MoveFast"]]),
            tokens_for(scenes[3], [["SlowDown"], [], ["LaneKeep"], ["Follow", "Agent#3"]])]
    return collate(scenes, cfg, toks)


def gen(seed=0):
    g = torch.Generator()
    g.manual_seed(seed)
    return g


# ----------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_output_shapes_every_variant(variant, batch):
    m = tiny_model(variant)
    out = m(batch, 5, generator=gen())
    b, a = batch.agent_mask.shape
    assert out.trajectories.shape == (b, a, 5, TF, 2)
    assert out.trajectories_local.shape == (b, a, 5, TF, 2)
    assert torch.isfinite(out.trajectories).all()
    pad = ~batch.agent_mask
    assert (out.trajectories[pad] == 0).all()
    if VARIANTS[variant]["decoder"] == "ours":
        assert out.token_ids.shape == (b, a, 5, 10)
        assert out.token_logits.shape == (b, a, 5, 10, VOCAB.size)
        assert out.token_attention.shape == (b, a, 5, TF, 10)
        assert (out.token_ids[pad] == VOCAB.pad_id).all()
        if VARIANTS[variant]["agent_attention"]:
            assert out.agent_attention.shape == (b, a, 5, 10, a)
        else:
            assert out.agent_attention is None
    else:
        assert out.token_ids is None and out.token_attention is None
    assert m.config.variant == variant


def test_config_validation():
    with pytest.raises(ValueError, match="decoder 'gru'"):
        NlcapConfig(decoder="gru")
    with pytest.raises(ValueError, match="reads no language"):
        NlcapConfig(decoder="lstm", token_attention=True, agent_attention=False)
    with pytest.raises(ValueError, match="unknown variant"):
        NlcapConfig.for_vocabulary(VOCAB, "transformer")
    with pytest.raises(ValueError, match="outside the vocabulary"):
        NlcapConfig(vocab_size=10)
    c = NlcapConfig.for_vocabulary(VOCAB, "ours")
    assert (c.sentence_hidden, c.embed_dim, c.token_hidden) == (32, 4, 4)
    assert c.agent_token_ids == VOCAB.agent_token_ids
    assert (c.mha_heads, c.mha_head_dim, c.agent_hidden, c.agent_out) == (6, 10, 32, 32)


def test_natural_sized_config_and_pretrained_embeddings(batch):
    class NaturalLike(SyntheticVocabulary):
        kind = "natural"

    vocab = NaturalLike()
    cfg = NlcapConfig.for_vocabulary(vocab, "ours", pretrained_embedding_dim=6,
                                     **{k: v for k, v in tiny_config().to_diff_dict().items()
                                        if k in ("future_steps", "map_dim", "agent_hidden",
                                                 "agent_out", "decoder_hidden")})
    assert (cfg.sentence_hidden, cfg.embed_dim, cfg.token_hidden) == (16, 16, 16)
    table = np.random.default_rng(1).normal(size=(vocab.size, 6)).astype(np.float32)
    torch.manual_seed(0)
    m = NlcapModel(cfg, vocab=vocab, pretrained_embeddings=table)
    w = m.token_embedding.embed.weight
    assert torch.equal(w, torch.from_numpy(table)) and not w.requires_grad
    assert m.token_embedding.proj.weight.shape == (16, 6)
    m.train()
    opt = torch.optim.Adam(m.generator_parameters(), 1e-2)
    lo = m.compute_losses(batch, 2, generator=gen())
    lo.total.backward()
    opt.step()
    assert torch.equal(m.token_embedding.embed.weight, torch.from_numpy(table))
    with pytest.raises(ValueError, match="shape"):
        NlcapModel(cfg, vocab=vocab, pretrained_embeddings=table[:, :5])


def test_natural_vocabulary_with_word_vectors_round_trip(scenes, tmp_path):
    natural = pytest.importorskip("nlcap.vocab.natural")
    vocab = natural.NaturalVocabulary.build(
        ["The agent slows down behind agent 2.", "The agent turns left at the junction.",
         "The agent keeps its lane and speeds up."], min_freq=1)
    vectors = np.random.default_rng(0).normal(size=(vocab.size, 50)).astype(np.float32)
    torch.manual_seed(0)
    small = {k: v for k, v in tiny_config().to_diff_dict().items()
             if k in ("future_steps", "max_lanes", "lane_points", "lanes_per_agent", "map_dim",
                      "agent_hidden", "agent_out", "decoder_hidden", "noise_dim")}
    m = NlcapModel.for_vocabulary(vocab, "ours", embeddings=vectors, **small).eval()
    assert m.config.vocab_kind == "natural" and m.config.pretrained_embedding_dim == 50
    assert m.config.embed_dim == 16
    m.save_pretrained(tmp_path)
    m2 = NlcapModel.from_pretrained(tmp_path).eval()
    assert type(m2.vocab).__name__ == "NaturalVocabulary" and m2.vocab.itos == vocab.itos
    assert torch.equal(m2.token_embedding.embed.weight, torch.from_numpy(vectors))
    assert not m2.token_embedding.embed.weight.requires_grad
    p1 = m.predict(scenes[:1], 2, descriptions=[["The agent turns left."]], seed=0)
    p2 = m2.predict(scenes[:1], 2, descriptions=[["The agent turns left."]], seed=0)
    assert p1[0].sentences[0][0] == vocab.tokenize("The agent turns left.")
    assert np.allclose(p1[0].trajectories, p2[0].trajectories, atol=1e-5)
    # "agent K" is the scene's K-th agent, as in imported captions (it was slot K here)
    from nlcap.data import select_agents

    sc = next(s for s in scenes if select_agents(s, 4) != sorted(select_agents(s, 4)))
    slot = select_agents(sc, 4).index(1)  # where the scene's agent 2 sits
    ids, _ = m.encode_descriptions([sc], [["The agent slows down behind agent 2."]])
    assert vocab.decode(ids[0, 0].tolist())[-1] == f"Agent#{slot + 1}"


def test_packed_token_encoder_is_exact():
    from nlcap.model.decoder import LanguageContext

    torch.manual_seed(0)
    ctx = LanguageContext(4, 4, 8, 4)
    x = torch.randn(37, 3, 7, 4)  # 111 rows: not a multiple of the packing factor
    with torch.no_grad():
        packed = ctx.pack_weights(x.device)
        assert packed is not None and packed["k"] > 1
        assert torch.allclose(ctx.encode(x, packed), ctx.encode(x), atol=1e-6)
    assert not any("packed" in k for k in ctx.state_dict())
    x.requires_grad_(True)
    ctx.encode(x, ctx.pack_weights(x.device)).pow(2).sum().backward()
    g1 = [p.grad.clone() for p in ctx.token_encoder.parameters()]
    gx = x.grad.clone()
    ctx.zero_grad()
    x.grad = None
    ctx.encode(x).pow(2).sum().backward()
    for a, b in zip(g1, ctx.token_encoder.parameters()):
        assert torch.allclose(a, b.grad, rtol=1e-4, atol=1e-5)
    assert torch.allclose(gx, x.grad, atol=1e-6)


# ----------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("variant", ["ours", "mha"])
def test_save_load_round_trip(variant, batch, tmp_path):
    m = tiny_model(variant)
    m.save_pretrained(tmp_path)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert "config.json" in files and "model.safetensors" in files and "vocab.json" in files
    assert not [f for f in files if f.endswith((".bin", ".pt", ".pkl"))]
    assert json.loads((tmp_path / "config.json").read_text())["decoder"] == m.config.decoder
    m2 = NlcapModel.from_pretrained(tmp_path).eval()
    assert m2.config.variant == variant
    assert m2.vocab is not None and m2.vocab.itos == VOCAB.itos
    sd1, sd2 = m.state_dict(), m2.state_dict()
    assert sd1.keys() == sd2.keys()
    for k in sd1:
        assert torch.allclose(sd1[k], sd2[k], atol=1e-5), k
    with torch.no_grad():
        o1, o2 = m(batch, 4, generator=gen(3)), m2(batch, 4, generator=gen(3))
    assert torch.allclose(o1.trajectories, o2.trajectories, atol=1e-5)
    if o1.token_ids is not None:
        assert torch.equal(o1.token_ids, o2.token_ids)


def test_from_pretrained_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        NlcapModel.from_pretrained(tmp_path)
    m = tiny_model("ours")
    m.save_pretrained(tmp_path)
    (tmp_path / "vocab.json").unlink()
    with pytest.raises(FileNotFoundError, match="vocab.json"):
        NlcapModel.from_pretrained(tmp_path)


def test_vocabulary_mismatch_is_refused():
    m = tiny_model("ours")

    class Small(SyntheticVocabulary):
        def __init__(self):
            super().__init__(["Stop", "Agent#1"])

    with pytest.raises(ValueError, match="does not match"):
        m.set_vocabulary(Small())


# ----------------------------------------------------------------------------- gradients
def test_backward_reaches_sentence_generator_through_straight_through(batch):
    m = tiny_model("ours", caption_weight=0.0, gan_weight=0.0).train()
    lo = m.compute_losses(batch, 3, generator=gen())
    lo.total.backward()  # min-of-N ADE only: any gradient here crossed the sampled tokens
    g = m.sentence.out.weight.grad
    assert g is not None and float(g.abs().sum()) > 0
    assert m.sentence.lstm.weight_ih_l0.grad.abs().sum() > 0

    # the official code's variant: the sample becomes an index, no gradient crosses it
    m2 = tiny_model("ours", caption_weight=0.0, gan_weight=0.0, straight_through=False).train()
    m2.compute_losses(batch, 3, generator=gen()).total.backward()
    g2 = m2.sentence.out.weight.grad
    assert g2 is None or float(g2.abs().sum()) == 0.0


def test_gumbel_no_nan_under_extreme_logits(batch):
    n = gumbel_noise((200000,), gen())
    assert torch.isfinite(n).all()
    logits = torch.tensor([[1e30, -1e30, 0.0], [-3e38, 3e38, 1.0]], requires_grad=True)
    ids, st = gumbel_sample(logits, tau=1e-4, generator=gen())
    assert ids.tolist() == [0, 1]
    (st * torch.arange(3.0)).sum().backward()
    assert torch.isfinite(logits.grad).all()

    m = tiny_model("ours").train()
    with torch.no_grad():
        m.sentence.out.bias.copy_(torch.linspace(-1e6, 1e6, VOCAB.size))
    m.set_gumbel_temperature(1e-3)
    lo = m.compute_losses(batch, 2, generator=gen())
    lo.total.backward()
    assert torch.isfinite(lo.total)
    for p in m.parameters():
        if p.grad is not None:
            assert torch.isfinite(p.grad).all()
    with pytest.raises(ValueError, match="positive"):
        m.set_gumbel_temperature(0.0)


def test_discriminator_loss_trains_only_the_discriminator(batch):
    m = tiny_model("lstm").train()
    d = m.discriminator_loss(batch, n_samples=2, generator=gen())
    d.backward()
    assert all(p.grad is not None for p in m.discriminator_parameters())
    assert all(p.grad is None for p in m.generator_parameters())
    ids = {id(p) for p in m.generator_parameters()} & {id(p) for p in m.discriminator_parameters()}
    assert not ids
    m.zero_grad(set_to_none=True)
    m.compute_losses(batch, 2, generator=gen()).total.backward()  # with the GAN term
    assert all(p.grad is None for p in m.discriminator_parameters())
    assert all(p.requires_grad for p in m.discriminator_parameters())
    assert any(p.grad is not None for p in m.generator_parameters())


# ----------------------------------------------------------------------------- masks
def test_masked_inputs_do_not_change_outputs(scenes, batch):
    m = tiny_model("ours")
    fixed = batch.tokens
    with torch.no_grad():
        ref = m(batch, 3, descriptions=fixed, generator=gen(5))
    b2 = collate(scenes, tiny_config().batch_config(),
                 [None if t is None else t.copy() for t in
                  [tokens_for(scenes[0], [["TurnLeft", "Follow", "Agent#2"], ["Yield", "Agent#1"],
                                          ["Stop"]]), None,
                   tokens_for(scenes[2], [["MoveFast"]]),
                   tokens_for(scenes[3], [["SlowDown"], [], ["LaneKeep"], ["Follow", "Agent#3"]])]])
    rng = torch.Generator().manual_seed(9)
    pv, am, lm = b2.past_valid, b2.agent_mask, b2.lane_mask
    b2.past[~pv] = torch.randn(b2.past[~pv].shape, generator=rng) * 50  # invalid past steps
    b2.past[~am] = torch.randn(b2.past[~am].shape, generator=rng) * 50  # padded agent slots
    b2.past_valid[~am] = True  # even a claimed-valid past in a padded slot
    b2.agent_type[~am] = 3
    b2.lanes[~lm] = torch.randn(b2.lanes[~lm].shape, generator=rng) * 30  # padded lanes
    b2.lane_attr[~lm] = 1.0
    b2.future = torch.randn(b2.future.shape, generator=rng)  # the future is never read
    tok = fixed.clone()
    eos = (tok == VOCAB.eos_id).long()
    after_eos = (torch.cumsum(eos, -1) - eos) > 0
    ignored = after_eos | ~batch.agent_mask.unsqueeze(-1)
    assert bool(ignored.any())
    tok[ignored] = VOCAB.stoi["TurnRight"]  # content after <eos> and in padded slots
    with torch.no_grad():
        out = m(b2, 3, descriptions=tok, generator=gen(5))
    assert torch.equal(out.trajectories, ref.trajectories)
    assert torch.equal(out.token_attention, ref.token_attention)
    assert torch.equal(out.agent_attention, ref.agent_attention)


def test_token_attention_masks_pad_and_sums_to_one(batch):
    m = tiny_model("ours")
    with torch.no_grad():
        out = m(batch, 2, descriptions=batch.tokens, generator=gen())
    readable = description_mask(batch.tokens, VOCAB.pad_id, VOCAB.eos_id) \
        & batch.agent_mask.unsqueeze(-1)
    w = out.token_attention  # [B, A, N, T, M]
    mask = readable[:, :, None, None, :].expand_as(w)
    assert (w[~mask] == 0).all()
    sums = w.sum(-1)
    has = readable.any(-1)[:, :, None, None].expand_as(sums)
    assert torch.allclose(sums[has], torch.ones_like(sums[has]), atol=1e-6)
    assert (sums[~has] == 0).all()
    # an all-<pad> description (the information-gain baseline) gives zero context, no NaN
    with torch.no_grad():
        empty = m(batch, 2, descriptions=torch.zeros_like(batch.tokens), generator=gen())
    assert (empty.token_attention == 0).all() and torch.isfinite(empty.trajectories).all()


def test_agent_attention_over_valid_agents_only(batch):
    m = tiny_model("ours")
    with torch.no_grad():
        out = m(batch, 2, descriptions=batch.tokens, generator=gen())
    w = out.agent_attention  # [B, A, N, M, A]
    is_agent = torch.isin(batch.tokens, torch.tensor(VOCAB.agent_token_ids))
    is_agent &= batch.agent_mask.unsqueeze(-1)
    rows = is_agent[:, :, None, :].expand(w.shape[:-1])
    sums = w.sum(-1)
    assert torch.allclose(sums[rows], torch.ones_like(sums[rows]), atol=1e-6)
    assert (sums[~rows] == 0).all()
    padded_slot = ~batch.agent_mask[:, None, None, None, :].expand_as(w)
    assert (w[padded_slot] == 0).all()
    assert bool(rows.any())


def test_agent_frames_are_causal_and_focal_is_identity(batch):
    origin, yaw = agent_frames(batch.past, batch.past_valid, batch.agent_mask)
    assert torch.allclose(origin[:, 0], batch.past[:, 0, -1])
    assert (yaw[:, 0] == 0).all()
    assert (yaw[~batch.agent_mask] == 0).all()
    w = masked_softmax(torch.randn(3, 5), torch.zeros(3, 5, dtype=torch.bool))
    assert (w == 0).all()


# ----------------------------------------------------------------------------- language
def test_editing_the_description_changes_the_trajectory(scenes):
    m = tiny_model("ours")
    left = m.predict(scenes[:2], 3, descriptions=[["TurnLeft"], {"v1": "TurnLeft"}], seed=1)
    right = m.predict(scenes[:2], 3, descriptions=[["TurnRight"], {"v1": "TurnRight"}], seed=1)
    assert left[0].sentences[0] == [["TurnLeft"]] * 3 and left[0].fixed[0]
    assert right[0].sentences[0] == [["TurnRight"]] * 3
    assert not np.allclose(left[0].trajectories[0], right[0].trajectories[0])
    # the described agent changes; in scene 1 the mapping named slot 1 ("v1")
    assert left[1].fixed == [False, True]
    assert not np.allclose(left[1].trajectories[1], right[1].trajectories[1])


def test_predict_is_deterministic_and_in_the_world_frame(scenes):
    m = tiny_model("ours")
    a = m.predict(scenes, 3, seed=7)
    b = m.predict(scenes, 3, seed=7)
    c = m.predict(scenes, 3, seed=8)
    for x, y in zip(a, b):
        assert np.array_equal(x.trajectories, y.trajectories) and x.sentences == y.sentences
    assert not all(np.allclose(x.trajectories, y.trajectories) for x, y in zip(a, c))
    cfg = m.config.batch_config()
    bt = collate(scenes, cfg)
    with torch.no_grad():
        g = torch.Generator().manual_seed(7)
        out = m(bt, 3, generator=g)
    for i, (s, p) in enumerate(zip(scenes, a)):
        assert p.scenario_id == s.scenario_id
        assert p.agent_index[0] == s.focal and len(p.agent_index) == min(s.n_agents, 4)
        assert p.trajectories.shape == (len(p.agent_index), 3, TF, 2)
        origin, yaw = s.frame()
        slots = list(range(len(p.agent_index)))
        expect = from_frame(out.trajectories[i, slots].numpy().astype(np.float64), origin, yaw)
        assert np.allclose(p.trajectories, expect, atol=1e-4)
        assert len(p.sentences) == len(slots) and len(p.sentences[0]) == 3
        json.dumps(p.to_dict())
    assert m.training is False


def test_predict_description_errors(scenes):
    m = tiny_model("ours")
    with pytest.raises(ValueError, match="not in the"):
        m.predict(scenes[:1], 2, descriptions=[["TurnLeftt"]])
    with pytest.raises(ValueError, match="track ids"):
        m.predict(scenes[:1], 2, descriptions=[{"nobody": ["Stop"]}])
    with pytest.raises(ValueError, match="2 scenes"):
        m.predict(scenes[:2], 2, descriptions=[None])
    with pytest.raises(ValueError, match="reads no descriptions"):
        tiny_model("lstm").predict(scenes[:1], 2, descriptions=[["Stop"]])
    with pytest.raises(ValueError, match="at most 8"):
        m.predict(scenes[:1], 2, descriptions=[[["Stop"] * 9]])


def test_seeded_forward_is_deterministic(batch):
    m = tiny_model("ours")
    with torch.no_grad():
        a, b = m(batch, 3, generator=gen(2)), m(batch, 3, generator=gen(2))
    assert torch.equal(a.trajectories, b.trajectories) and torch.equal(a.token_ids, b.token_ids)
    torch.manual_seed(0)
    m1 = NlcapModel(tiny_config("ours"), vocab=VOCAB)
    torch.manual_seed(0)
    m2 = NlcapModel(tiny_config("ours"), vocab=VOCAB)
    assert all(torch.equal(p, q) for p, q in zip(m1.parameters(), m2.parameters()))


def test_greedy_sentences_are_shared_across_samples(batch):
    m = tiny_model("ours")
    with torch.no_grad():
        out = m(batch, 4, generator=gen(), greedy=True)
    ids = out.token_ids
    assert (ids == ids[:, :, :1]).all()
    assert not torch.allclose(out.trajectories[:, :, 0], out.trajectories[:, :, 1])


# ----------------------------------------------------------------------------- losses
def test_min_ade_joint_closed_form():
    fut = torch.zeros(1, 2, 3, 2)
    fut[0, 0, :, 0] = torch.tensor([1.0, 2.0, 3.0])
    valid = torch.ones(1, 2, 3, dtype=torch.bool)
    am = torch.tensor([[True, True]])
    pred = fut.unsqueeze(2).repeat(1, 1, 2, 1, 1)
    pred[0, :, 0, :, 1] += 1.0  # sample 0: every point 1 m off
    pred[0, 1, 1, :, 1] += 4.0  # sample 1: agent 1 4 m off, agent 0 exact
    ade, count = losses.joint_ade(pred, fut, valid, am)
    assert torch.allclose(ade, torch.tensor([[1.0, 2.0]])) and count.tolist() == [6.0]
    assert float(losses.min_ade_joint(pred, fut, valid, am)) == pytest.approx(1.0)
    # masked agents and steps do not count
    am2 = torch.tensor([[True, False]])
    assert float(losses.min_ade_joint(pred, fut, valid, am2)) == pytest.approx(0.0)
    v2 = valid.clone()
    v2[0, 0, :2] = False
    ade2, count2 = losses.joint_ade(pred, fut, v2, am)
    assert count2.tolist() == [4.0] and torch.allclose(ade2, torch.tensor([[1.0, 3.0]]))
    # nothing valid: zero, still differentiable
    p = pred.clone().requires_grad_(True)
    z = losses.min_ade_joint(p, fut, torch.zeros_like(valid), am)
    z.backward()
    assert float(z.detach()) == 0.0 and p.grad is not None
    with pytest.raises(ValueError, match="does not match"):
        losses.joint_ade(pred, fut[:, :, :2], valid, am)


def test_caption_cross_entropy_ignores_pad_and_undescribed():
    v = 6
    tokens = torch.tensor([[[1, 4, 2, 0], [1, 5, 2, 0]]])
    has = torch.tensor([[True, False]])
    logits = torch.zeros(1, 2, 4, v)
    ce = losses.caption_cross_entropy(logits, tokens, has)
    assert float(ce) == pytest.approx(np.log(v))
    # confident and right on described non-pad positions: ~0, whatever elsewhere
    good = torch.full((1, 2, 4, v), -20.0)
    for j, t in enumerate(tokens[0, 0].tolist()):
        good[0, 0, j, t] = 20.0
    assert float(losses.caption_cross_entropy(good, tokens, has)) < 1e-6
    assert float(losses.caption_cross_entropy(good, tokens, torch.zeros_like(has))) == 0.0
    with pytest.raises(ValueError, match="outside"):
        losses.caption_cross_entropy(logits, tokens + 10, has)


def test_gan_bce():
    real, fake = torch.tensor([10.0, -10.0]), torch.tensor([-10.0, 10.0])
    m = torch.tensor([True, False])
    assert float(losses.discriminator_bce(real, fake, m, m)) < 1e-3
    assert float(losses.generator_bce(fake, m)) > 9.0
    assert float(losses.generator_bce(fake, torch.zeros(2, dtype=torch.bool))) == 0.0


def test_losses_for_every_variant_backpropagate(batch):
    for variant in VARIANTS:
        m = tiny_model(variant, teacher_forcing=0.5).train()
        lo = m.compute_losses(batch, 2, generator=gen())
        lo.total.backward()
        parts = lo.items()
        assert set(parts) == {"loss", "ade", "caption", "gan"}
        assert all(np.isfinite(v) for v in parts.values())
        if VARIANTS[variant]["decoder"] == "ours":
            assert parts["caption"] > 0
        counts = m.count_parameters()
        assert counts["total"] == counts["predictor"] + counts["discriminator"] > 0


# ----------------------------------------------------------------------------- trained
def _turn_data(n, seed):
    rng = np.random.default_rng(seed)
    scenes, toks = [], []
    for i in range(n):
        left = i % 2 == 0
        sc = scene(f"t{seed}-{i}", rng, n_agents=2, turn=0.5 if left else -0.5)
        scenes.append(sc)
        word = "TurnLeft" if left else "TurnRight"
        toks.append(tokens_for(sc, [[word], ["LaneKeep"]]))
    return scenes, toks


def test_trained_model_turns_to_the_side_its_words_say():
    """A small model trained on scenes whose past cannot tell a left from a right turn: the
    words TurnLeft / TurnRight bend its predictions to opposite sides at the horizon."""
    torch.manual_seed(0)
    cfg = tiny_config("ours", teacher_forcing=1.0, gan_weight=0.0, dropout=0.0, n_samples=2,
                      decoder_hidden=16, agent_hidden=16, agent_out=16, map_dim=16)
    m = NlcapModel(cfg, vocab=VOCAB).train()
    train, ttoks = _turn_data(64, 1)
    opt = torch.optim.Adam(m.generator_parameters(), 1e-2)
    g = gen(0)
    bc = cfg.batch_config()
    batches = [collate(train[k:k + 32], bc, ttoks[k:k + 32]) for k in range(0, 64, 32)]
    for step in range(120):
        lo = m.compute_losses(batches[step % 2], generator=g)
        opt.zero_grad()
        lo.total.backward()
        opt.step()
    test, _ = _turn_data(20, 2)
    n = 4
    left = m.predict(test, n, descriptions=[["TurnLeft"]] * 20, seed=0)
    right = m.predict(test, n, descriptions=[["TurnRight"]] * 20, seed=0)

    def lateral(p, s):  # focal agent, mean over samples, lateral offset at the horizon
        origin, yaw = s.frame()
        local = (p.trajectories[0, :, -1] - origin) @ np.array(
            [[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]]).T
        return float(local[:, 1].mean())

    ok = sum(lateral(pl, s) > 0 > lateral(pr, s) for pl, pr, s in zip(left, right, test))
    assert ok >= 16, f"only {ok}/20 test agents bend left for TurnLeft and right for TurnRight"


def _train_and_count(teacher_forcing: float, n_samples: int, steps: int) -> int:
    torch.manual_seed(0)
    cfg = tiny_config("ours", teacher_forcing=teacher_forcing, gan_weight=0.0,
                      n_samples=n_samples, decoder_hidden=16, agent_hidden=16, agent_out=16,
                      map_dim=16)
    m = NlcapModel(cfg, vocab=VOCAB).train()
    train, ttoks = _turn_data(64, 1)
    opt = torch.optim.Adam(m.generator_parameters(), 1e-2)
    g = gen(0)
    bc = cfg.batch_config()
    batches = [collate(train[k:k + 32], bc, ttoks[k:k + 32]) for k in range(0, 64, 32)]
    for step in range(steps):
        lo = m.compute_losses(batches[step % 2], generator=g)
        opt.zero_grad()
        lo.total.backward()
        opt.step()
    test, _ = _turn_data(20, 2)
    left = m.predict(test, 4, descriptions=[["TurnLeft"]] * 20, seed=0)
    right = m.predict(test, 4, descriptions=[["TurnRight"]] * 20, seed=0)

    def lateral(p, s):
        origin, yaw = s.frame()
        rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        return float(((p.trajectories[0, :, -1] - origin) @ rot.T)[:, 1].mean())

    return sum(lateral(pl, s) > 0 > lateral(pr, s) for pl, pr, s in zip(left, right, test))


@pytest.mark.slow
def test_words_are_grounded_with_partial_teacher_forcing():
    """Mostly the paper's setting: the decoder reads *sampled* sentences for 3 in 4
    described agents (gradient through the Gumbel straight-through path), the reference for
    the rest. With teacher_forcing=0 and a past that cannot tell left from right, nothing
    ties TurnLeft to the left rather than the right (both mappings give the same min-of-N
    loss); here that run learned the mirror image (0/20), so the trainer should keep some
    teacher forcing."""
    ok = _train_and_count(teacher_forcing=0.25, n_samples=6, steps=300)
    assert ok >= 16, f"only {ok}/20 test agents follow TurnLeft / TurnRight"


def test_generated_descriptions_follow_the_layout(batch):
    m = tiny_model("ours")
    with torch.no_grad():
        out = m(batch, 8, generator=gen())
    ids = out.token_ids[batch.agent_mask]  # [agents, N, M]
    assert (ids[..., 0] == m.config.bos_id).all()
    v = m.vocab
    body = ids[..., 1:]
    before_eos = torch.cumsum((body == v.eos_id).long(), -1) == 0
    assert not ((body == v.bos_id) & before_eos).any()
    assert not ((body == v.unk_id) & before_eos).any()  # closed synthetic vocabulary
    lp = torch.log_softmax(out.token_logits, -1)
    assert torch.isfinite(lp).all()


# ----------------------------------------------------------------------------- the generator
def test_autoregressive_generator_reads_what_it_said(batch):
    """Free-running greedy decoding and the teacher-forced logits agree when the reference
    is the greedy sentence itself (the generator reads its previous token either way)."""
    m = tiny_model("ours")
    assert m.config.sentence_feedback and m.sentence.token_in is not None
    with torch.no_grad():
        gr = m(batch, 2, generator=gen(), greedy=True)
        ids = gr.token_ids[:, :, 0]  # [B, A, M], <pad> after <eos> and in padded slots
        raw = gr.token_logits.argmax(-1)[:, :, 0]  # the generator's own sequence
        tf = m(batch, 2, generator=gen(), greedy=True, reference_tokens=raw)
    am = batch.agent_mask.bool()
    assert torch.allclose(tf.token_logits[am], gr.token_logits[am], atol=1e-5)
    # a different reference changes the later slots' logits: the feedback is read
    other = torch.full_like(raw, VOCAB.stoi["Stop"])
    other[..., 0] = VOCAB.bos_id
    with torch.no_grad():
        tf2 = m(batch, 2, generator=gen(), greedy=True, reference_tokens=other)
    assert not torch.allclose(tf2.token_logits[am][..., 2:, :], gr.token_logits[am][..., 2:, :])
    assert torch.equal(ids[am][:, 0], torch.full_like(ids[am][:, 0], VOCAB.bos_id))


def test_paper_generator_without_feedback(batch):
    m = tiny_model("ours", sentence_feedback=False).train()
    assert m.sentence.token_in is None
    out = m(batch, 3, generator=gen())
    assert out.token_ids.shape[:3] == (*batch.agent_mask.shape, 3)
    # without feedback the logits do not depend on the reference
    with torch.no_grad():
        m.eval()
        a = m(batch, 2, generator=gen(), greedy=True).token_logits
        b = m(batch, 2, generator=gen(), greedy=True,
              reference_tokens=torch.zeros(*batch.agent_mask.shape, 10, dtype=torch.long)
              ).token_logits
    assert torch.equal(a, b)


def test_feedback_gradient_crosses_the_fed_back_sample(batch):
    m = tiny_model("ours", caption_weight=0.0, gan_weight=0.0).train()
    m.compute_losses(batch, 3, generator=gen()).total.backward()
    g = m.sentence.token_in.weight.grad  # reached only through the straight-through one-hots
    assert g is not None and float(g.abs().sum()) > 0


def test_description_dropout_feeds_the_empty_description(batch):
    m = tiny_model("ours", description_dropout=1.0).train()
    lo = m.compute_losses(batch, 2, generator=gen())
    am = batch.agent_mask.bool()
    assert bool((lo.output.token_ids[am] == VOCAB.pad_id).all())
    assert torch.isfinite(lo.total)
    m = tiny_model("ours", description_dropout=0.0).train()
    lo = m.compute_losses(batch, 2, generator=gen())
    assert bool((lo.output.token_ids[am] != VOCAB.pad_id).any())
    with pytest.raises(ValueError, match="description_dropout"):
        tiny_config("ours", teacher_forcing=0.5, description_dropout=0.6)


def test_teacher_forcing_and_description_dropout_may_sum_to_one():
    """0.9 + 0.1 splits every draw (1 - 0.9 < 0.1 in binary floating point, which must not
    count against it); anything clearly above one is refused."""
    cfg = tiny_config("ours", teacher_forcing=0.9, description_dropout=0.1)
    assert cfg.teacher_forcing + cfg.description_dropout == pytest.approx(1.0)
    with pytest.raises(ValueError, match="teacher_forcing 0.9"):
        tiny_config("ours", teacher_forcing=0.9, description_dropout=0.11)


def test_no_references_only_the_dropout_reads_empty_words(batch):
    """Without reference tokens nothing is teacher-forced: only description dropout gives an
    agent the empty description (it used to be teacher forcing + dropout: every agent)."""
    m = tiny_model("ours", teacher_forcing=0.9, description_dropout=0.1).train()
    seen = []
    fwd = m.forward

    def spy(*a, **k):
        seen.append(k["description_mask"])
        return fwd(*a, **k)

    m.forward = spy
    b = dataclasses.replace(batch, tokens=None)
    g = gen(3)
    for _ in range(20):
        m.compute_losses(b, 2, generator=g)
    frac = float(torch.stack(seen).float().mean())
    assert 0.0 < frac < 0.3  # about description_dropout, not 1.0


def test_predict_description_keys_and_agent_slots(scenes):
    m = tiny_model("ours")
    sc = scenes[1]  # two agents
    ids, mask = m.encode_descriptions([sc], [{sc.track_ids[1]: "TurnLeft"}])
    assert mask.tolist() == [[False, True, False, False]]
    # a key that is not a str names the same track (Scene keeps ids as str)
    ids2, mask2 = m.encode_descriptions([sc.replace(track_ids=("7", "8"))], [{8: "TurnLeft"}])
    assert mask2.tolist() == [[False, True, False, False]] and torch.equal(ids2, ids)
    with pytest.raises(ValueError, match="names Agent#4, but the scene has 2"):
        m.predict([sc], 2, descriptions=[[["Yield", "Agent#4"]]])
    m.predict([sc], 2, descriptions=[[["Yield", "Agent#2"]]])  # slot 1 exists


def test_layout_holds_under_extreme_logits():
    m = tiny_model("ours")
    s = m.sentence
    V = VOCAB.size
    for lg in (torch.full((2, V), -2e4), torch.full((2, V), float("-inf")),
               torch.tensor([[float("inf")] * V] * 2)):
        for t in range(s.max_tokens):
            out = s._constrain(lg, t)
            assert torch.isfinite(out).all()
            allowed = s.layout_mask[t] == 0
            assert bool((out[:, allowed].min(1).values > out[:, ~allowed].max(1).values).all()) \
                if (~allowed).any() else True
    x = torch.randn(3, V, requires_grad=True)
    out = s._constrain(x, 1)
    assert torch.equal(out[:, s.layout_mask[1] == 0], x[:, s.layout_mask[1] == 0])


def test_sampled_sentences_name_only_agents_the_scene_has(batch):
    """Agent#k is slot k - 1: a scene with fewer agents never hears an Agent#k it lacks, even
    from a generator that prefers the agent tokens above all, in sampling and in the
    teacher-forced logits alike; present agents stay sayable."""
    m = tiny_model("ours")
    agent_ids = m.config.agent_token_ids
    with torch.no_grad():
        m.sentence.out.bias[agent_ids] += 50.0  # every slot's favourite word is an agent
        out = m(batch, 16, generator=gen())
        ref = out.token_logits.argmax(-1)[:, :, 0]
        tf = m(batch, 2, generator=gen(), reference_tokens=ref)
    am = batch.agent_mask.bool()
    n_present = am.sum(1)  # slots are filled from 0: the scene's agents are 0..n-1
    for b in range(am.shape[0]):
        ids = out.token_ids[b][am[b]]  # [agents, N, M]
        for k, t in enumerate(agent_ids):
            said = bool((ids == t).any())
            if k >= int(n_present[b]):
                assert not said, f"scene {b} ({int(n_present[b])} agents) said Agent#{k + 1}"
                lg = tf.token_logits[b][am[b]][..., 1:, t]
                assert bool((lg <= -1e3).all())
        assert bool(torch.isin(ids, torch.tensor(agent_ids[: int(n_present[b])])).any())
    # the row-wise constraint keeps its shape contract
    s = m.sentence
    with pytest.raises(ValueError, match="forbid rows"):
        s._constrain(torch.zeros(3, VOCAB.size), 1,
                     forbid=(torch.tensor(agent_ids), torch.zeros(2, 4, dtype=torch.bool)))


def test_a_checkpoint_missing_a_tensor_is_refused(tmp_path):
    """transformers gave a tensor the file lacks uninitialised memory (NaN, or 1e31) and only
    logged it, which the CLI hides: nlcap sample then ran on garbage, exit 0."""
    from safetensors.torch import load_file, save_file

    m = tiny_model("ours")
    m.save_pretrained(tmp_path)
    f = tmp_path / "model.safetensors"
    sd = load_file(f)
    del sd["decoder.init_h.weight"]
    save_file(sd, f, metadata={"format": "pt"})
    with pytest.raises(ValueError, match=r"missing keys: decoder\.init_h\.weight"):
        NlcapModel.from_pretrained(tmp_path)
    sd["decoder.init_h.weight"] = m.state_dict()["decoder.init_h.weight"]
    sd["extra.weight"] = torch.zeros(2)
    save_file(sd, f, metadata={"format": "pt"})
    with pytest.raises(ValueError, match=r"unexpected keys: extra\.weight"):
        NlcapModel.from_pretrained(tmp_path)
    del sd["extra.weight"]
    save_file(sd, f, metadata={"format": "pt"})
    m2, info = NlcapModel.from_pretrained(tmp_path, output_loading_info=True)
    assert not info["missing_keys"]


def test_predict_reads_the_empty_description_as_all_pad(scenes):
    """[] and "" are the empty description (all <pad>: what description dropout trains and
    information gain compares with), not <bos> <eos>; specials are not words; n_samples
    0 is an error, not the default."""
    m = tiny_model("ours")
    sc = scenes[0]
    for empty in ([], ""):
        ids, mask = m.encode_descriptions([sc], [[empty]])
        assert mask[0, 0] and (ids[0, 0] == VOCAB.pad_id).all()
    a = m.predict([sc], 2, descriptions=[[[]]], seed=1)[0]
    b = collate([sc], m.config.batch_config())
    dm = torch.tensor([[True, False, False, False]])
    with torch.no_grad():
        pad = m(b, 2, generator=gen(1), description_mask=dm,
                descriptions=torch.zeros(1, 4, m.config.max_tokens, dtype=torch.long))
    want = m._scene_predictions([sc], b, pad, dm)[0]
    np.testing.assert_array_equal(a.trajectories, want.trajectories)
    assert a.sentences[0] == [[], []]  # slot 0 read the empty description
    for bad in (["TurnLeft", "<eos>", "Stop"], ["<unk>"]):
        with pytest.raises(ValueError, match="special tokens"):
            m.encode_descriptions([sc], [[bad]])
    with pytest.raises(ValueError, match="n_samples must be positive, got 0"):
        m.predict([sc], 0)


def test_predict_refuses_another_time_base(scenes):
    """A config the trainer wrote records dt: another step length or history is refused (a
    model for 0.1 s steps on ETH/UCY's 0.4 s predicted on the wrong clock, silently)."""
    sc = scenes[0]
    m = tiny_model("ours", dt=sc.dt)
    m.predict([sc], 2)
    with pytest.raises(ValueError, match=r"0\.4 s per step, the model was trained on 0\.1 s"):
        m.predict([sc.replace(dt=0.4)], 2)
    m3 = tiny_model("ours", dt=sc.dt, past_steps=sc.n_past + 1)
    with pytest.raises(ValueError, match=f"{sc.n_past} past steps, the model was trained on"):
        m3.predict([sc], 2)
    tiny_model("ours").predict([sc.replace(dt=0.4)], 2)  # a config without dt: not checked
