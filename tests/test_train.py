import json
import os

import numpy as np
import pytest
import torch

from nlcap.data import load_scenes, write_scenes
from nlcap.evaluate import constant_velocity, evaluate, evaluate_run, horizons
from nlcap.train import TrainConfig, epoch_order, split_of, train
from conftest import make_scene


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "ds"
    write_scenes([make_scene(i, n_agents=2 + i % 3, n_past=8, n_future=12) for i in range(48)], out)
    return out


def _cfg(tiny, out, **kw):
    base = dict(data=str(tiny), out=str(out), epochs=2, batch_size=8, seed=5, progress=False,
                decoder="lstm")
    base.update(kw)
    return TrainConfig(**base)


def _weights(run):
    from safetensors.torch import load_file

    return load_file(str(run / "checkpoint" / "model.safetensors"))


def test_resume_ends_where_an_uninterrupted_run_ends(tiny, tmp_path):
    train(_cfg(tiny, tmp_path / "a"))
    train(_cfg(tiny, tmp_path / "b", epochs=1))
    train(_cfg(tiny, tmp_path / "b"), resume=True)
    wa, wb = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    sa = json.loads((tmp_path / "a" / "trainer_state.json").read_text())
    sb = json.loads((tmp_path / "b" / "trainer_state.json").read_text())
    assert sa["history"] == sb["history"] and sa["epoch"] == 2
    # a different seed trains differently
    train(_cfg(tiny, tmp_path / "c", seed=6))
    wc = _weights(tmp_path / "c")
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


def test_interrupted_language_run_resumes_bit_for_bit(tiny, tmp_path, monkeypatch):
    """A run of ``ours`` with the GAN (Gumbel sampling, both optimisers, the temperature
    schedule) interrupted after its first epoch's checkpoint and resumed with the same
    settings ends where the uninterrupted run ends."""
    import nlcap.train as T

    train(_cfg(tiny, tmp_path / "a", decoder="ours"))
    orig = T.save_checkpoint

    def crash(*a, **k):
        orig(*a, **k)
        raise KeyboardInterrupt("interrupted after the checkpoint")

    monkeypatch.setattr(T, "save_checkpoint", crash)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(tiny, tmp_path / "b", decoder="ours"))
    monkeypatch.setattr(T, "save_checkpoint", orig)
    assert json.loads((tmp_path / "b" / "trainer_state.json").read_text())["epoch"] == 1
    train(_cfg(tiny, tmp_path / "b", decoder="ours"), resume=True)
    wa, wb = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    sa = json.loads((tmp_path / "a" / "trainer_state.json").read_text())
    sb = json.loads((tmp_path / "b" / "trainer_state.json").read_text())
    assert sa["history"] == sb["history"]


def test_epoch_losses_are_means_over_the_batches_that_gave_them(tiny, tmp_path, monkeypatch):
    """With the GAN on, generator and discriminator steps alternate: each loss in the history
    is the mean over its own steps (not over all batches)."""
    from nlcap.model import NlcapModel

    seen: dict[str, list[float]] = {"ade": [], "disc": []}
    gen, disc = NlcapModel.compute_losses, NlcapModel.discriminator_loss

    def rec_gen(self, *a, **k):
        out = gen(self, *a, **k)
        seen["ade"].append(out.items()["ade"])
        return out

    def rec_disc(self, *a, **k):
        out = disc(self, *a, **k)
        seen["disc"].append(float(out.detach()))
        return out

    monkeypatch.setattr(NlcapModel, "compute_losses", rec_gen)
    monkeypatch.setattr(NlcapModel, "discriminator_loss", rec_disc)
    state = train(_cfg(tiny, tmp_path / "g", epochs=1))
    (rec,) = state["history"]
    assert len(seen["ade"]) >= 2 and len(seen["disc"]) >= 2
    assert rec["ade"] == pytest.approx(np.mean(seen["ade"]), rel=1e-12)
    assert rec["disc"] == pytest.approx(np.mean(seen["disc"]), rel=1e-12)


def test_validation_mean_is_over_scenes_with_a_future(tmp_path):
    """validate() averages the min-of-N joint ADE over the scenes with a valid future, over
    all its batches: a scene whose agents all leave at t = 0 does not count."""
    from nlcap.model import losses as L
    from nlcap.train import ArrayCache, make_model, validate

    scenes = [make_scene(i, n_agents=2, n_past=8, n_future=12) for i in range(70)]
    gone = scenes[3].valid.copy()
    gone[:, 8:] = False
    scenes[3] = scenes[3].replace(valid=gone)
    write_scenes(scenes, tmp_path / "ds")
    ds = load_scenes(tmp_path / "ds")
    from nlcap.vocab.base import SyntheticVocabulary

    cfg = TrainConfig(data=str(tmp_path / "ds"), out=str(tmp_path / "r"), decoder="lstm",
                      seed=3)
    model = make_model(cfg, SyntheticVocabulary(), None, 8, 12)
    cache = ArrayCache(ds, range(70), model.config.batch_config(), None)
    got = validate(model, cache, cfg)
    model.eval()
    g = torch.Generator().manual_seed(cfg.seed + 1)
    per = []
    with torch.no_grad():
        for k in (0, 64):  # validate's batches of 64
            b = cache.batch(list(range(k, min(70, k + 64))))
            out = model(b, cfg.n_samples, generator=g)
            ade, count = L.joint_ade(out.trajectories, b.future, b.future_valid, b.agent_mask)
            per += ade.amin(1)[count > 0].tolist()
    assert len(per) == 69 and got == pytest.approx(np.mean(per), rel=1e-6)


def test_every_rank_gets_the_same_number_of_rows():
    from nlcap.train import rank_rows

    for n in (1, 16, 17, 45, 65, 100):
        order = np.random.default_rng(n).permutation(n)
        for world in (1, 2, 3, 4):
            parts = [rank_rows(order, r, world) for r in range(world)]
            assert len({len(p) for p in parts}) == 1
            assert set(np.concatenate(parts)) == set(order)  # every row, a few twice
            assert sum(map(len, parts)) - n < world
    assert np.array_equal(rank_rows(np.arange(5), 0, 1), np.arange(5))


def test_resume_refuses_a_checkpoint_of_two_epochs_and_recovers_a_renamed_one(tiny, tmp_path):
    import shutil

    run = tmp_path / "a"
    train(_cfg(tiny, run, epochs=1))
    assert (run / "checkpoint" / "trainer_epoch.txt").read_text() == "1\n"
    # stopped between _atomic_dir's two renames: only .checkpoint.old is there
    shutil.copytree(run, tmp_path / "b")
    os.replace(tmp_path / "b" / "checkpoint", tmp_path / "b" / ".checkpoint.old")
    assert train(_cfg(tiny, tmp_path / "b"), resume=True)["epoch"] == 2
    # stopped after the weights of epoch 2 were written, before the trainer state
    (run / "checkpoint" / "trainer_epoch.txt").write_text("2\n")
    with pytest.raises(ValueError, match=r"stopped while saving a checkpoint \(trainer_state"
                                         r".json epoch 1, trainer_state.pt epoch 1, "
                                         r"checkpoint/trainer_epoch.txt epoch 2\)"):
        train(_cfg(tiny, run), resume=True)


def test_refuses_to_overwrite_a_run(tiny, tmp_path):
    train(_cfg(tiny, tmp_path / "a", epochs=1))
    with pytest.raises(FileExistsError, match="--resume"):
        train(_cfg(tiny, tmp_path / "a", epochs=1))


def test_language_model_trains_and_evaluates(tiny, tmp_path):
    train(_cfg(tiny, tmp_path / "ours", decoder="ours", epochs=1))
    ds = load_scenes(tiny)
    res = evaluate_run(str(tmp_path / "ours"), ds, split="all")
    assert res["model"] == "ours" and res["convention"] == "independent"
    assert res["horizon_steps"] == {"1s": 9, "3s": 11}
    for k in ("minADE@1s", "minFDE@3s", "entropy", "kde_nll", "info_gain_bits",
              "entropy_joint", "info_gain_joint_bits"):
        assert np.isfinite(res[k]), k
    assert res["entropy_units"] == "nats"
    # how peaked the token attention is, beside uniform weights over the same tokens: a
    # maximum is never below the mean weight 1 / k
    assert res["token_attention_peak_uniform"] <= res["token_attention_peak"] <= 1.0
    assert 0.0 <= res["token_attention_peaked"] <= 1.0
    # determinism for a seed
    assert evaluate_run(str(tmp_path / "ours"), ds, split="all") == res
    assert res["noise_scale"] == 1.0
    # the paper mode: its jitter follows the seed, and its entropy is entropy_paper_nats
    run = str(tmp_path / "ours")
    p0 = evaluate_run(run, ds, split="all", entropy_mode="paper")
    p1 = evaluate_run(run, ds, split="all", entropy_mode="paper", seed=1)
    for r in (p0, p1):
        assert r["entropy_mode"] == "paper" and r["entropy"] == r["entropy_paper_nats"]
        assert np.isfinite(r["info_gain_bits"]) and np.isfinite(r["info_gain_joint_bits"])
    assert p0["entropy"] != p1["entropy"]
    assert p0["minFDE@3s"] == res["minFDE@3s"]  # the jitter draws nothing the samples use
    # the paper entropy of the most likely description is one value whatever the mode: the
    # pad and joint entropies draw their jitter from streams of their own
    assert p0["entropy_paper_nats"] == res["entropy_paper_nats"]
    # too few samples for an entropy: the rest is still evaluated
    one = evaluate_run(run, ds, split="all", n_samples=1)
    assert np.isfinite(one["minFDE@3s"]) and one["n_samples"] == 1
    assert not {"entropy", "entropy_paper_nats", "info_gain_bits"} & set(one)
    two = evaluate_run(run, ds, split="all", n_samples=2)  # kde: fine; paper: needs 3
    assert np.isfinite(two["entropy"]) and np.isfinite(two["info_gain_bits"])
    assert "entropy_paper_nats" not in two
    assert "entropy" not in evaluate_run(run, ds, split="all", n_samples=2, entropy_mode="paper")


def test_noise_scale_shrinks_the_spread(tiny, tmp_path):
    """The latent noise scale: 1 is the model as trained (the same figures), 0 its mean (a
    plain decoder then draws N identical samples, the entropy at the KDE's floor), and less
    noise gives less spread; a bad scale is refused."""
    from nlcap.model import NlcapModel

    train(_cfg(tiny, tmp_path / "lstm", epochs=1))
    ds = load_scenes(tiny)
    run = str(tmp_path / "lstm")
    base = evaluate_run(run, ds, split="all")
    assert evaluate_run(run, ds, split="all", noise_scale=1.0) == base
    half = evaluate_run(run, ds, split="all", noise_scale=0.5)
    zero = evaluate_run(run, ds, split="all", noise_scale=0.0)
    assert zero["entropy"] < half["entropy"] < base["entropy"]
    # N identical points: each one's density is the kernel's peak, 1 / (2 pi 0.01 m^2)
    assert zero["entropy"] == pytest.approx(np.log(2 * np.pi * 0.01), abs=1e-4)
    model = NlcapModel.from_pretrained(tmp_path / "lstm" / "checkpoint")
    from nlcap.data import BatchConfig, collate

    b = collate([ds[i] for i in range(4)], BatchConfig())
    out = model(b, 6, noise_scale=0.0).trajectories
    assert torch.allclose(out, out[:, :, :1].expand_as(out))
    with pytest.raises(ValueError, match="noise_scale"):
        model(b, 6, noise_scale=-1.0)
    with pytest.raises(ValueError, match="constant velocity"):
        evaluate(ds, None, split="all", noise_scale=0.5)


def test_constant_velocity_is_exact_on_straight_lines():
    from nlcap.data import collate
    from nlcap.scene import Scene

    t = np.arange(50, dtype=np.float32)
    pos = np.stack([t * 1.5, t * 0.5], -1)[None]
    s = Scene("cv", "test", 0.1, 20, ("a",), ("vehicle",), pos, np.zeros((1, 50)),
              np.zeros((1, 50, 2)), np.ones((1, 50), bool))
    b = collate([s])
    pred = constant_velocity(b)
    assert np.allclose(pred[0, 0, 0], b.future[0, 0].numpy(), atol=1e-4)


def test_cv_evaluation_and_horizons(tiny):
    ds = load_scenes(tiny)
    res = evaluate(ds, None, split="all")
    assert res["model"] == "constant_velocity" and res["n_samples"] == 1
    assert res["minFDE@3s"] >= res["minFDE@1s"]
    assert res["miss_threshold_m"] == 2.0
    # the 1 s metrics are over the agents valid at 1 s: on these gapless tracks, at least
    # the agents valid at the later horizon
    assert isinstance(res["agents@1s"], int) and res["agents@1s"] >= res["agents"] > 0
    # the miss rate falls as the threshold grows, and nothing misses by a kilometre
    rates = [evaluate(ds, None, split="all", miss_threshold=m)["MR@3s"] for m in (0.01, 2.0, 1e3)]
    assert rates[0] > 0.5 and rates[0] >= rates[1] >= rates[2] == 0.0
    assert res["MR@3s"] == rates[1]
    with pytest.raises(ValueError, match="miss threshold"):
        evaluate(ds, None, split="all", miss_threshold=0.0)
    assert horizons(0.4, 12) == {"1s": 1, "3s": 7}  # 3 s rounds to the 8th step at 2.5 Hz


def test_rebalanced_epochs_draw_half_from_each_group():
    described = np.array([True] * 10 + [False] * 90)
    order = epoch_order(described, 0, 0, True)
    assert len(order) == 100 and described[order].sum() == 50
    assert np.array_equal(order, epoch_order(described, 0, 0, True))
    assert not np.array_equal(order, epoch_order(described, 0, 1, True))
    assert sorted(epoch_order(described, 0, 0, False)) == list(range(100))


def test_split_is_stable():
    assert split_of("abc") == split_of("abc")
    shares = [split_of(f"s{i}") for i in range(2000)]
    assert 0.75 < shares.count("train") / 2000 < 0.85


def test_split_keeps_a_recording_whole():
    from nlcap.splits import split_group

    assert split_group("sumo-s1-c0003-v12-t1050") == "sumo-s1-c0003"
    assert split_group("sumo-s1-c0003-vped.1-t5") == "sumo-s1-c0003"
    assert split_group("eth/biwi_eth@120") == split_group("eth/biwi_eth@125") == "eth/biwi_eth"
    assert split_group("a@b@7") == "a@b"
    assert split_group("0a1b2c") == "0a1b2c"  # an Argoverse / Waymo scenario: its own
    # every window of a chunk lands where the chunk lands; chunks spread over the splits
    for c in range(40):
        got = {split_of(f"sumo-s1-c{c:04d}-v{v}-t{t}") for v in range(5) for t in range(0, 900, 45)}
        assert got == {split_of(f"sumo-s1-c{c:04d}")}
    assert {split_of(f"sumo-s1-c{c:04d}") for c in range(40)} == {"train", "val", "test"}
    assert {split_of(f"log{k}@{s}") for k in range(3) for s in range(50)} == \
        {split_of(f"log{k}") for k in range(3)}


def test_no_vehicle_second_is_in_two_splits(sim_dataset):
    """Windows of one SUMO chunk overlap in time and share vehicles: the split must not put
    a vehicle's same steps in two splits. The window-level hash (the rule before) does so on
    this very dataset, so the check can fail. (Any two splits, not only train / test as
    bench/split_leak.py counts.)"""
    from conftest import load_bench

    bench = load_bench("split_leak")
    ds = load_scenes(sim_dataset)
    steps = ds[0].n_steps
    wins = []
    for s in ds:
        chunk, t = bench.WINDOW.match(s.scenario_id).groups()
        wins.append((s.scenario_id, chunk, int(t), set(s.track_ids)))

    def leaks(rule):
        n = 0
        for i, (a, ca, ta, va) in enumerate(wins):
            for b, cb, tb, vb in wins[i + 1:]:
                if ca == cb and abs(ta - tb) < steps and va & vb and rule(a) != rule(b):
                    n += 1
        return n

    assert leaks(bench.window_rule) > 0
    assert leaks(split_of) == 0


def test_bad_config():
    with pytest.raises(ValueError, match="apply to --decoder ours"):
        TrainConfig(data="x", out="y", decoder="lstm", no_attention=True).validate()
    with pytest.raises(ValueError, match="needs --captions"):
        TrainConfig(data="x", out="y", vocab="natural").validate()


def test_ddp_two_processes_on_cpu(tiny, tmp_path):
    import shutil
    import subprocess
    import sys

    torchrun = shutil.which("torchrun")
    if torchrun is None:
        pytest.skip("torchrun is not on PATH")
    out = tmp_path / "ddp"
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "-m", "nlcap.train", "--data", str(tiny), "--decoder", "ours",
                        "--epochs", "1", "--batch-size", "8", "--out", str(out),
                        # 33 scenes: 17 + 16 rows would be 3 steps on one rank and 2 on the
                        # other (a collective mismatch); the order is padded to 17 + 17
                        "--max-train-scenes", "33",
                        "--no-progress"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    state = json.loads((out / "trainer_state.json").read_text())
    assert state["ddp"] == {"world_size": 2, "params_in_sync": True}
    assert (out / "checkpoint" / "model.safetensors").is_file()


def test_sample_cli_with_an_edited_description(tiny, tmp_path, capsys):
    from nlcap.cli import main

    run = tmp_path / "ours"
    train(_cfg(tiny, run, decoder="ours", epochs=1))
    args = ["sample", str(run), "--data", str(tiny), "--index", "0", "-n", "2", "--json"]
    assert main(args + ["--description", "TurnLeft Agent#2"]) == 0
    left = json.loads(capsys.readouterr().out)
    assert [s["tokens"] for s in left["samples"]] == [["TurnLeft", "Agent#2"]] * 2
    assert len(left["samples"][0]["trajectory"]) == 12
    assert main(args + ["--description", "Stop"]) == 0
    stop = json.loads(capsys.readouterr().out)
    assert stop["samples"][0]["trajectory"] != left["samples"][0]["trajectory"]
    assert main(args + ["--description", "Fly"]) == 2
    assert "words ['Fly'] are not in the synthetic vocabulary" in capsys.readouterr().err


def test_model_settings_from_the_config_are_checked(tiny, tmp_path):
    with pytest.raises(ValueError, match="unknown model settings"):
        TrainConfig(data="x", out="y", model={"sentence_hiden": 16}).validate()
    train(_cfg(tiny, tmp_path / "h", decoder="ours", epochs=1, model={"sentence_hidden": 6}))
    cfg = json.loads((tmp_path / "h" / "checkpoint" / "config.json").read_text())
    assert cfg["sentence_hidden"] == 6 and cfg["description_dropout"] == 0.1


@pytest.mark.slow
def test_table_rows_trained_in_parallel_match_one_trained_here(tiny, tmp_path, capsys):
    """`nlcap table --jobs 2` trains rows in worker processes; the lstm row is the same as
    a run trained and evaluated in this process with the same settings."""
    from nlcap.cli import main

    assert main(["table", "--data", str(tiny), "--quick", "--jobs", "2", "--json",
                 "--out", str(tmp_path / "t")]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [r["model"] for r in rows] == ["constant_velocity", "lstm", "mha", "ours_no_attention",
                                          "ours_no_agent_attention", "ours"]
    train(TrainConfig(data=str(tiny), out=str(tmp_path / "lstm"), decoder="lstm", epochs=2,
                      seed=0, max_train_scenes=400, progress=False))
    here = evaluate_run(str(tmp_path / "lstm"), load_scenes(tiny), seed=0)
    assert rows[1] == here


def test_evaluation_scores_the_described_agents_with_their_reference_words(tiny, tmp_path):
    """With reference descriptions, the described agents are scored on their own, and a
    language model also from its reference and the empty description; those extra passes
    draw from their own random stream, so every other metric is what it is without them."""
    import shutil

    from nlcap.cli import main

    described = tmp_path / "described"
    shutil.copytree(tiny, described)
    assert main(["annotate", str(described)]) == 0
    train(_cfg(described, tmp_path / "ours", decoder="ours", epochs=1))
    with_refs = evaluate_run(str(tmp_path / "ours"), load_scenes(described), split="all")
    without = evaluate_run(str(tmp_path / "ours"), load_scenes(tiny), split="all")
    for k in ("minFDE@3s", "minADE@1s", "entropy", "info_gain_bits", "entropy_joint"):
        assert with_refs[k] == without[k], k
    assert "described_agents" not in without and "minFDE@3s_reference_words" not in without
    assert 0 < with_refs["described_agents"] <= with_refs["agents"]
    keys = [f"min{m}@3s_{w}" for m in ("ADE", "FDE")
            for w in ("described", "reference_words", "empty_words")]
    assert all(np.isfinite(with_refs[k]) for k in keys)
    by_word, by_word_ref = (with_refs["per_token_minFDE@3s"],
                            with_refs["per_token_minFDE@3s_reference_words"])
    assert by_word_ref and set(by_word_ref) == set(by_word)
    assert all(by_word_ref[w]["count"] == by_word[w]["count"] for w in by_word)
    # the words reach the decoder: reading the references is not reading nothing
    assert with_refs["minFDE@3s_reference_words"] != with_refs["minFDE@3s_empty_words"]
    # a model without language (here constant velocity) is scored on the same agents,
    # with no word passes
    plain = evaluate(load_scenes(described), None, split="all")
    assert plain["described_agents"] == with_refs["described_agents"]
    assert np.isfinite(plain["minFDE@3s_described"]) and "minFDE@3s_empty_words" not in plain


def test_resume_refuses_other_settings(tiny, tmp_path):
    """A resumed run keeps the settings its folder records: another teacher forcing (as after
    a default changed) is refused, naming it; more epochs and another place are allowed."""
    train(_cfg(tiny, tmp_path / "a", epochs=1, decoder="ours", teacher_forcing=0.25))
    with pytest.raises(ValueError, match=r"teacher_forcing: saved 0.25, now 0.9"):
        train(_cfg(tiny, tmp_path / "a", epochs=2, decoder="ours", teacher_forcing=0.9),
              resume=True)
    state = train(_cfg(tiny, tmp_path / "a", epochs=2, decoder="ours", teacher_forcing=0.25,
                       progress=False, log_every=5), resume=True)
    assert state["epoch"] == 2


# ----------------------------------------------------------------------------- captions
LONG = "The agent slows down gently behind the other car and then turns left at the corner."
SHORT = "The agent stops."


@pytest.fixture(scope="module")
def tiny_captions(tiny, tmp_path_factory):
    """Captions for the tiny scenes (agent a0: a long caption on even scenes, a short one on
    odd ones), imported with 4 agents, and a natural vocabulary saved from them."""
    from nlcap.annotation.captions import import_captions, write_captions
    from nlcap.vocab.natural import NaturalVocabulary

    d = tmp_path_factory.mktemp("tinycaps")
    ds = load_scenes(tiny)
    rows = [f"test-{i},a0,{LONG if i % 2 == 0 else SHORT}\n" for i in range(48)]
    (d / "c.csv").write_text("scenario_id,track_id,caption\n" + "".join(rows))
    res = import_captions(d / "c.csv", ds)
    assert res.accepted == 48
    write_captions(res, d / "caps", scenes=ds)
    NaturalVocabulary.build([LONG, SHORT], min_freq=1).save(d / "vocab")
    return d


def test_token_source_counts_the_descriptions_it_cuts(tiny, tiny_captions):
    from nlcap.train import TokenSource
    from nlcap.vocab import load_vocabulary
    from nlcap.vocab.natural import tokenize

    ds, vocab = load_scenes(tiny), load_vocabulary(tiny_captions / "vocab")
    n_long = len(tokenize(LONG))
    assert n_long == 16 and len(tokenize(SHORT)) == 3
    ts = TokenSource(ds, vocab, 10, 4, str(tiny_captions / "caps"))
    r = ts.report
    assert (r["captions"], r["captions_matched"], r["captions_selected"]) == (48, 48, 48)
    assert r["agents_described"] == 48 and r["scenes_described"] == 48
    assert r["targets_truncated"] == 24 and r["target_tokens_cut"] == 24 * (n_long - 8)
    assert r["longest_target"] == n_long and r["references_truncated"] == 24
    assert r["slots_recomputed"] == 0 and r["scenes_fingerprint_match"] is True
    assert "24 of 48 descriptions (50 %) cut to max_tokens - 2 = 8" in ts.summary_line()
    assert vocab.decode(ts.ids(0)[0]) == tokenize(LONG)[:8]  # what the model is taught
    wide = TokenSource(ds, vocab, 18, 4, str(tiny_captions / "caps"))
    assert wide.report["targets_truncated"] == 0
    assert vocab.decode(wide.ids(0)[0]) == tokenize(LONG)


def test_natural_training_reports_captions_and_takes_max_tokens(tiny, tiny_captions, tmp_path,
                                                                capsys):
    """max_tokens is a model setting (model: {max_tokens: N}); the training log and
    trainer_state.json say how many descriptions were matched and cut."""
    cfg = _cfg(tiny, tmp_path / "nat", decoder="ours", epochs=1, vocab="natural",
               captions=str(tiny_captions / "caps"), vocab_dir=str(tiny_captions / "vocab"),
               model={"max_tokens": 18}, progress=True)
    state = train(cfg)
    lang = json.loads((tmp_path / "nat" / "trainer_state.json").read_text())["language"]
    assert lang == state["language"]
    assert lang["max_tokens"] == 18 and lang["targets_truncated"] == 0
    assert lang["captions_matched"] == 48
    err = capsys.readouterr().err
    assert "48 of 48 match an agent" in err and "0 of 48 descriptions" in err
    cfg10 = json.loads((tmp_path / "nat" / "checkpoint" / "config.json").read_text())
    assert cfg10["max_tokens"] == 18
    res = evaluate_run(str(tmp_path / "nat"), load_scenes(tiny), split="all",
                       captions=str(tiny_captions / "caps"))
    assert res["captions"]["captions_matched"] == 48 and np.isfinite(res["bleu"])
    assert "tok:none" in res["bleu_signature"]
    assert 0.0 <= res["generated_unk_fraction"] <= 1.0
    # nlcap sample --description goes through the natural tokenizer: a caption as written
    # ("The", "stops.") was refused word by word before
    from nlcap.cli import main

    args = ["sample", str(tmp_path / "nat"), "--data", str(tiny), "--index", "0", "-n", "1",
            "--json"]
    assert main(args + ["--description", "The agent stops."]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["samples"][0]["tokens"] == ["the", "agent", "stops"]
    assert main(args + ["--description", "The agent flies."]) == 2
    assert "['flies'] are not in the natural vocabulary" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # argparse: -n must be positive
        main(args + ["-n", "0"])
    assert e.value.code == 2


def test_captions_of_other_scenes_are_refused(tiny, tiny_captions, tmp_path):
    from nlcap.annotation.captions import import_captions, write_captions
    from nlcap.train import TokenSource
    from nlcap.vocab import load_vocabulary

    (tmp_path / "c.csv").write_text("scenario_id,track_id,caption\nother-1,a0,The car stops.\n"
                                    "test-1,a9,The car stops.\n")
    write_captions(import_captions(tmp_path / "c.csv", None), tmp_path / "caps")
    ds, vocab = load_scenes(tiny), load_vocabulary(tiny_captions / "vocab")
    with pytest.raises(ValueError, match=r"none of its 2 captions matches") as e:
        TokenSource(ds, vocab, 10, 4, str(tmp_path / "caps"))
    assert str(tmp_path / "caps") in str(e.value) and str(tiny) in str(e.value)
    with pytest.raises(ValueError, match="none of its 2 captions"):
        evaluate(ds, None, split="all", captions=str(tmp_path / "caps"))


def test_agent_slots_follow_the_models_max_agents(tiny, tmp_path):
    """Captions imported with --max-agents 2 and trained with 4: "agent K" is the Agent#k of
    the slot the model gives agent K (recomputed), not the plain noun of the import."""
    from nlcap.annotation.captions import import_captions, write_captions
    from nlcap.train import TokenSource
    from nlcap.vocab.natural import NaturalVocabulary, agent_token

    ds = load_scenes(tiny)
    i, (sid, tracks, sel) = next((i, x) for i, x in enumerate(ds.agent_slots(4))
                                 if len(x[2]) == 4)
    (tmp_path / "c.csv").write_text(
        "scenario_id,track_id,caption\n"
        f"{sid},{tracks[sel[0]]},The agent slows down behind agent 2 and agent 3.\n")
    res = import_captions(tmp_path / "c.csv", ds, max_agents=2)
    write_captions(res, tmp_path / "caps", scenes=ds)
    slots4 = [sel.index(a) for a in range(len(tracks))]
    want = ["the", "agent", "slows", "down", "behind", agent_token(2, slots4), "and",
            agent_token(3, slots4)]
    assert want[5].startswith("Agent#") and want[7].startswith("Agent#")
    ts = TokenSource(ds, NaturalVocabulary.build(["x"], min_freq=1), 20, 4, str(tmp_path / "caps"))
    assert ts.words[i][0] == want
    assert ts.report["slots_recomputed"] == 1 and ts.report["captions_max_agents"] == 2
    assert "recomputed for 1 captions (imported with max_agents 2)" in ts.summary_line()


def test_predict_cli_writes_world_frame_samples(tiny, tmp_path, capsys):
    """nlcap predict: one row per (scene, agent, sample) with the Argoverse 2 challenge's
    columns first; the rows are model.predict's world-frame samples for the same seed."""
    import pyarrow.parquet as pq

    from nlcap.cli import main
    from nlcap.model import NlcapModel

    run = tmp_path / "ours"
    train(_cfg(tiny, run, decoder="ours", epochs=1))
    out = tmp_path / "pred.parquet"
    args = ["predict", str(run), "--data", str(tiny), "--split", "all", "-n", "3", "--seed", "4",
            "--out", str(out), "--json"]
    assert main(args) == 0
    res = json.loads(capsys.readouterr().out)
    tb = pq.read_table(out).to_pylist()
    ds = load_scenes(tiny)
    assert res["scenes"] == len(ds) and res["rows"] == len(tb) == 3 * res["agents"]
    assert pq.read_schema(out).names[:5] == ["scenario_id", "track_id", "probability",
                                              "predicted_trajectory_x", "predicted_trajectory_y"]
    model = NlcapModel.from_pretrained(run / "checkpoint")
    want = model.predict(ds.scenes(range(len(ds))), 3, seed=4)
    rows = iter(tb)
    for p, s in zip(want, ds.scenes(range(len(ds)))):
        for a, tid in enumerate(p.track_ids):
            for j in range(3):
                r = next(rows)
                assert (r["scenario_id"], r["track_id"], r["sample"]) == (s.scenario_id, tid, j)
                assert r["probability"] == pytest.approx(1 / 3)
                np.testing.assert_allclose(r["predicted_trajectory_x"], p.trajectories[a, j, :, 0],
                                           atol=1e-6)
                np.testing.assert_allclose(r["predicted_trajectory_y"], p.trajectories[a, j, :, 1],
                                           atol=1e-6)
                assert r["sentence"] == " ".join(p.sentences[a][j])
                assert r["focal"] == (p.agent_index[a] == s.focal)
                # world frame: the first predicted step is next to the agent's t = 0 position
                here = s.positions[p.agent_index[a], s.n_past - 1]
                assert np.hypot(r["predicted_trajectory_x"][0] - here[0],
                                r["predicted_trajectory_y"][0] - here[1]) < 5.0
    # the same call writes the same file; an existing file needs --overwrite
    assert main(args) == 2
    assert main(args + ["--overwrite"]) == 0
    capsys.readouterr()
    assert pq.read_table(out).to_pylist() == tb
    # the challenge's format takes 60 steps at 0.1 s: this model predicts 12
    assert main(args[:-1] + ["--format", "av2", "--out", str(tmp_path / "av2.parquet")]) == 1
    assert "scores 60 future steps" in capsys.readouterr().err
    from nlcap.export import AV2_COLUMNS, _schema

    assert tuple(_schema("av2").names) == AV2_COLUMNS


def test_val_data_flag(tiny, tmp_path, capsys):
    """The README and the trainer's warning named --val-data, which `nlcap train` did not
    accept (only a YAML config could set it)."""
    from nlcap.cli import main

    val = tmp_path / "val"
    write_scenes([make_scene(100 + i, n_agents=2, n_past=8, n_future=12) for i in range(5)], val)
    run = tmp_path / "run"
    assert main(["train", "--data", str(tiny), "--val-data", str(val), "--decoder", "lstm",
                 "--epochs", "1", "--batch-size", "8", "--out", str(run), "--no-progress"]) == 0
    state = json.loads((run / "trainer_state.json").read_text())
    assert state["val_scenes"] == {"source": "val_data", "scenes": 5}
