"""Speed of the predictor (paper-sized models, synthetic vocabulary), CPU.

Figures are wall clock, best of the repeats. ``infer_agents_per_s``, ``train_agents_per_s``
and ``train_scenes_per_s`` run on torch's intra-op threads as set for the process
(``model_threads``, e.g. 2 on a 2-core machine); every figure ending ``_1thread`` runs on
one thread, which a busy shared machine disturbs far less (there, two OpenMP threads per
process can be many times slower than one); ``_per_cpu_s`` figures divide by this process's
CPU time instead of the wall clock (less disturbed still).

- ``infer_agents_per_s``: forward of ``ours``, N = 6 samples, batch 256 scenes x 4 agents,
  no gradient, descriptions *sampled* by the untrained generator (the worst case for the
  language decoder: almost every sampled sentence names an agent, so the token encoder is
  re-run for nearly every row at every step). ``infer_agents_per_s_described_1thread``:
  the same with fixed descriptions drawn from a synthetic-label mix (2 in 7 name an
  agent), the cost a trained generator's sentences give.
  ``infer_agents_per_s_<variant>_1thread`` for the other variants.
- ``train_agents_per_s``: one generator step of ``ours`` (min-of-N ADE + caption CE + GAN
  term, backward, Adam) on batch 32 (the paper's), N = 6; ``train_scenes_per_s`` the same
  in scenes; ``train_agents_per_s_<variant>_1thread``;
  ``train_agents_per_s_batch128_1thread`` (batch 128). These use the model's own
  defaults (teacher forcing 0: every sample decodes a sentence sampled by the untrained
  generator, which almost always names an agent, the token encoder's worst case);
  ``train_agents_per_s_trainer_defaults_1thread`` is the step ``nlcap train`` runs by
  default (teacher forcing 0.9, description dropout 0.1, dropout 0.2: most agents read
  their reference description, here the :data:`MIX` labels, 2 in 7 naming an agent);
  ``train_agents_per_s_trainer_defaults_sample_all_1thread`` the same step with a sentence
  sampled for every agent, fixed descriptions included (``NlcapModel.skip_fixed_sampling =
  False``, the plain computation), beside it for the speed-up of that exact shortcut (every
  agent of the bench's batch has a description; where fewer have one, as on real data, the
  shortcut gains less).
  ``train_agents_per_s_trainer_schedule_1thread``: what ``nlcap train`` gets through per
  second of its steps with the GAN on (its default): it alternates by batch, a generator
  step (the one above) on even batches and a discriminator step on odd ones (the
  trainer's model predicts that batch's fakes without gradient, then the discriminator
  learns real against fake), so this is the agents of two batches over one step of each
  (validation and batching not included).
- ``predict_scenes_per_s_1thread``: :meth:`NlcapModel.predict` on 32 Scenes, N = 6
  (collation and the world-frame transform included).
- ``infer_agents_per_s_reference_1thread`` / ``..._described_reference_1thread``: the
  sampled / described inference with the language decoder's exact shortcuts switched off
  (``LanguageContext.fast = False``: every row re-encoded over all its tokens at every step
  with the plain LSTM, the model's definition), beside the figures above for the speed-up.
- ``train_agents_per_s_ddp2``: the same generator step trained by two processes through
  the trainer's DDP path (``torchrun --nproc_per_node 2 -m nlcap.train``: gloo,
  ``DistributedDataParallel`` over the trainer's step module, one thread per process),
  global batch 32 (16 scenes per rank, the paper's 32 per optimiser step); wall clock of a
  step, between barriers, in agents of both ranks. ``train_agents_per_s_ddp2_rank32``: 32
  scenes per rank (64 per optimiser step). ``train_agents_per_s_ddp2_trainer_defaults``:
  global batch 32 (16 per rank: ``--batch-size 16`` under torchrun; the trainer's default
  is 32 per rank) with the trainer's default settings. ``train_agents_per_s_1proc_1thread`` is the one
  process, one thread figure measured right before them, for the ratio (each rank is a
  fresh process, so the two figures see the same machine within seconds). On a machine
  whose two cores are busy with other work, two processes gain little or lose.
  ``train_agents_per_cpu_s_ddp2`` / ``..._rank32``: agents per CPU second of both ranks
  together (against ``train_agents_per_cpu_s_1thread``: what splitting the batch and
  synchronising costs, the machine's load aside).
- ``model_load_avg_1min``: the machine's 1-minute load average when the timings ended (on a
  shared machine every figure moves with it).
- ``params_<variant>``: parameters that predict (the discriminator, which only trains,
  is ``params_discriminator``).
"""

from __future__ import annotations

import copy
import os
import time

import numpy as np

VARIANTS = ("ours", "ours_no_agent_attention", "ours_no_attention", "mha", "lstm")
MIX = (["MoveFast", "LaneKeep"], ["SlowDown", "Stop"], ["TurnLeft"], ["TurnRight", "SpeedUp"],
       ["Follow", "Agent#2"], ["Yield", "Agent#1"], ["MoveSlow", "LaneChangeLeft"])


def bench_scenes(n: int, seed: int = 0):
    """Scenes shaped like the SUMO windows: 2 s past, 3 s future at 10 Hz, 4 agents on a
    grid of 3.5 m lanes (about 24 centerlines within 60 m), some turning."""
    from nlcap.scene import Lane, Scene

    rng = np.random.default_rng(seed)
    tp, tf = 20, 30
    lanes = []
    for k in range(6):
        off = (k - 2.5) * 3.5
        xs = np.linspace(-70, 70, 15)
        lanes.append(Lane(f"h{k}", np.stack([xs, np.full_like(xs, off)], -1)))
        lanes.append(Lane(f"v{k}", np.stack([np.full_like(xs, off + 20), xs], -1)))
    for k in range(12):
        a = np.linspace(0, np.pi / 2, 10)
        r = 8 + k
        lanes.append(Lane(f"t{k}", np.stack([20 - r + r * np.sin(a), -r + r * np.cos(a)], -1),
                          is_intersection=True, turn_direction="left" if k % 2 else "right"))
    out = []
    for i in range(n):
        pos = np.zeros((4, tp + tf, 2), np.float32)
        for a in range(4):
            p = rng.normal(0, 15, 2)
            yaw = rng.choice([0, np.pi / 2, np.pi, -np.pi / 2])
            v = rng.uniform(0.2, 1.4)
            w = rng.choice([-0.05, 0.0, 0.05])
            for t in range(tp + tf):
                if t >= tp:
                    yaw += w
                p = p + v * np.array([np.cos(yaw), np.sin(yaw)])
                pos[a, t] = p
        d = np.diff(pos, axis=1)
        head = np.concatenate([np.arctan2(d[:, :1, 1], d[:, :1, 0]),
                               np.arctan2(d[..., 1], d[..., 0])], 1)
        out.append(Scene(scenario_id=f"b{i}", source="bench", dt=0.1, n_past=tp,
                         track_ids=tuple(f"a{k}" for k in range(4)),
                         agent_types=("vehicle",) * 4, positions=pos, heading=head,
                         velocity=np.zeros_like(pos), valid=np.ones((4, tp + tf), bool),
                         lanes=tuple(lanes)))
    return out


def _bench_data(n_scenes: int):
    """The synthetic vocabulary, :func:`bench_scenes` (``n_scenes``) and a description per
    agent drawn from :data:`MIX` (``[4, M]`` ids per scene)."""
    from nlcap.vocab.base import SyntheticVocabulary

    vocab = SyntheticVocabulary()
    scenes = bench_scenes(n_scenes)
    rng = np.random.default_rng(1)
    toks = [np.array([vocab.encode(MIX[rng.integers(len(MIX))], max_len=10) for _ in range(4)])
            for _ in scenes]
    return vocab, scenes, toks


def _bench_batch(n_scenes: int, lo: int = 0, hi: int | None = None):
    """The bench's training batch: scenes ``lo:hi`` of :func:`_bench_data` (``n_scenes``),
    as :func:`run` builds them."""
    from nlcap.data import collate
    from nlcap.model import NlcapConfig

    vocab, scenes, toks = _bench_data(n_scenes)
    cfg = NlcapConfig.for_vocabulary(vocab, "ours")
    hi = n_scenes if hi is None else hi
    return vocab, cfg, collate(scenes[lo:hi], cfg.batch_config(), toks[lo:hi])


def _trainer_model(vocab, decoder: str = "ours"):
    """The model as ``nlcap train`` builds it by default (teacher forcing 0.9, description
    dropout 0.1, dropout 0.2), seeded."""
    import torch

    from nlcap.train import TrainConfig, make_model

    torch.manual_seed(0)
    return make_model(TrainConfig(data="-", out="-", decoder=decoder), vocab, None)


def _ddp_rank(per_rank: int, reps: int, trainer_defaults: bool = False) -> None:
    """One rank of :func:`train_ddp` (started by it as ``speed_model.py --ddp-rank``, with
    the torchrun environment): the trainer's DDP set-up, timed generator steps; rank 0
    prints the best step's seconds as JSON."""
    import json

    import torch

    torch.set_num_threads(1)
    from torch.nn.parallel import DistributedDataParallel as DDP

    from nlcap.model import NlcapModel
    from nlcap.train import _dist, _GenStep

    rank, world, _ = _dist()  # the trainer's own initialisation (gloo on CPU)
    import torch.distributed as dist

    vocab, cfg, batch = _bench_batch(per_rank * world, rank * per_rank, (rank + 1) * per_rank)
    torch.manual_seed(0)
    model = (_trainer_model(vocab) if trainer_defaults else NlcapModel(cfg, vocab=vocab)).train()
    step_mod = DDP(_GenStep(model), find_unused_parameters=True)  # as nlcap.train does
    opt = torch.optim.Adam(model.generator_parameters(), 1e-3)

    def step():
        loss = step_mod(batch, "gen")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()
    best = best_cpu = float("inf")
    for _ in range(reps):
        dist.barrier()
        t, c = time.perf_counter(), time.process_time()
        step()
        dist.barrier()
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    print(json.dumps({"step_s": best, "cpu_s": best_cpu}))
    dist.destroy_process_group()


def train_ddp(per_rank: int, reps: int, world: int = 2, trainer_defaults: bool = False
              ) -> tuple[float, float]:
    """Agents per second of the generator step trained by ``world`` processes (see the
    module docs, ``train_agents_per_s_ddp2``; each rank one thread, niced like the caller)
    and agents per CPU second of all ranks together (each rank's best step)."""
    import json
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", MASTER_ADDR="127.0.0.1",
               MASTER_PORT=str(port), WORLD_SIZE=str(world), LOCAL_WORLD_SIZE=str(world))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    from nlcap.alloc import is_tuned

    flags = (["--trainer-defaults"] if trainer_defaults else []) + \
        (["--malloc-tuned"] if is_tuned() else [])
    procs = [subprocess.Popen([sys.executable, os.path.abspath(__file__), "--ddp-rank",
                               str(per_rank), str(reps)] + flags,
                              env=dict(env, RANK=str(r), LOCAL_RANK=str(r)),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for r in range(world)]
    try:  # a rank that dies after joining would leave the other waiting in gloo for 30 min
        outs = [p.communicate(timeout=900) for p in procs]
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        raise RuntimeError("DDP bench ranks did not finish within 900 s") from None
    for r, (p, (_, err)) in enumerate(zip(procs, outs)):
        if p.returncode != 0:
            raise RuntimeError(f"DDP bench rank {r} failed ({p.returncode}): {err.strip()[-2000:]}")
    res = [json.loads(o.strip().splitlines()[-1]) for o, _ in outs]
    agents = 4.0 * per_rank * world
    return agents / res[0]["step_s"], agents / sum(r["cpu_s"] for r in res)


def _best(fn, reps: int, clock=time.perf_counter) -> float:
    fn()
    best = float("inf")
    for _ in range(reps):
        t = clock()
        fn()
        best = min(best, clock() - t)
    return best


def run(quick: bool) -> dict[str, float]:
    import torch

    from nlcap.data import collate
    from nlcap.model import NlcapConfig, NlcapModel
    from nlcap.model.decoder import LanguageContext

    reps = 2 if quick else 5
    vocab, scenes, toks = _bench_data(256)
    cfg0 = NlcapConfig.for_vocabulary(vocab, "ours")
    big = collate(scenes, cfg0.batch_config(), toks)
    small = collate(scenes[:32], cfg0.batch_config(), toks[:32])
    b128 = collate(scenes[:128], cfg0.batch_config(), toks[:128])
    out: dict[str, float] = {"model_threads": float(torch.get_num_threads())}
    models = {}
    for v in VARIANTS:
        torch.manual_seed(0)
        models[v] = NlcapModel(NlcapConfig.for_vocabulary(vocab, v), vocab=vocab)
        c = models[v].count_parameters()
        out[f"params_{v}"] = float(c["predictor"])
        out["params_discriminator"] = float(c["discriminator"])

    def infer(m, batch, clock=time.perf_counter, **kw):
        m.eval()
        with torch.no_grad():
            return _best(lambda: m(batch, 6, **kw), reps, clock)

    def train(m, batch, clock=time.perf_counter):
        # on a copy: Adam's steps would otherwise change the shared model, and so what every
        # later figure decodes (its sentences name fewer agents as it trains)
        m = copy.deepcopy(m)
        m.train()
        opt = torch.optim.Adam(m.generator_parameters(), 1e-3)

        def step():
            lo = m.compute_losses(batch, 6)
            opt.zero_grad()
            lo.total.backward()
            opt.step()
        return _best(step, reps, clock)

    def train_pair(m, batch):
        """A generator step and then a discriminator step, each with its own Adam, as
        ``nlcap train`` alternates them by batch (the discriminator's step predicts its
        fakes without gradient)."""
        m = copy.deepcopy(m)
        m.train()
        opt_g = torch.optim.Adam(m.generator_parameters(), 1e-3)
        opt_d = torch.optim.Adam(m.discriminator_parameters(), 2.5e-4)

        def pair():
            lo = m.compute_losses(batch)
            opt_g.zero_grad()
            lo.total.backward()
            opt_g.step()
            ld = m.discriminator_loss(batch)
            opt_d.zero_grad()
            ld.backward()
            opt_d.step()
        return _best(pair, reps)

    agents = lambda b: float(b.agent_mask.sum())  # noqa: E731
    m = models["ours"]
    n = torch.get_num_threads()
    out["infer_agents_per_s"] = agents(big) / infer(m, big)
    out["train_agents_per_s"] = agents(small) / train(m, small)
    out["train_scenes_per_s"] = out["train_agents_per_s"] / 4.0
    try:
        torch.set_num_threads(1)
        for v in VARIANTS if not quick else ("ours", "lstm", "mha"):
            suffix = "_1thread" if v == "ours" else f"_{v}_1thread"
            out[f"infer_agents_per_s{suffix}"] = agents(big) / infer(models[v], big)
            out[f"train_agents_per_s{suffix}"] = agents(small) / train(models[v], small)
        cpu = time.process_time
        out["infer_agents_per_cpu_s_1thread"] = agents(big) / infer(m, big, cpu)
        out["train_agents_per_cpu_s_1thread"] = agents(small) / train(m, small, cpu)
        out["infer_agents_per_s_described_1thread"] = agents(big) / infer(
            m, big, descriptions=big.tokens)
        out["train_agents_per_s_batch128_1thread"] = agents(b128) / train(m, b128)
        mt = _trainer_model(vocab)
        out["train_agents_per_s_trainer_defaults_1thread"] = agents(small) / train(mt, small)
        out["train_agents_per_s_trainer_schedule_1thread"] = \
            2 * agents(small) / train_pair(mt, small)
        NlcapModel.skip_fixed_sampling = False
        try:
            mt = _trainer_model(vocab)
            out["train_agents_per_s_trainer_defaults_sample_all_1thread"] = \
                agents(small) / train(mt, small)
        finally:
            NlcapModel.skip_fixed_sampling = True
        m.eval()
        out["predict_scenes_per_s_1thread"] = 32 / _best(
            lambda: m.predict(scenes[:32], 6, seed=0), reps)
        LanguageContext.fast = False
        try:
            out["infer_agents_per_s_reference_1thread"] = agents(big) / infer(m, big)
            out["infer_agents_per_s_described_reference_1thread"] = agents(big) / infer(
                m, big, descriptions=big.tokens)
        finally:
            LanguageContext.fast = True
    finally:
        torch.set_num_threads(n)
    # two processes (DDP) against one process on one thread, measured back to back
    torch.set_num_threads(1)
    try:
        out["train_agents_per_s_1proc_1thread"] = agents(small) / train(m, small)
    finally:
        torch.set_num_threads(n)
    out["train_agents_per_s_ddp2"], out["train_agents_per_cpu_s_ddp2"] = train_ddp(16, reps + 1)
    out["train_agents_per_s_ddp2_rank32"], out["train_agents_per_cpu_s_ddp2_rank32"] = \
        train_ddp(32, reps + 1)
    out["train_agents_per_s_ddp2_trainer_defaults"], \
        out["train_agents_per_cpu_s_ddp2_trainer_defaults"] = train_ddp(16, reps + 1,
                                                                       trainer_defaults=True)
    if hasattr(os, "getloadavg"):
        out["model_load_avg_1min"] = round(os.getloadavg()[0], 2)
    return out


if __name__ == "__main__":
    import json
    import sys

    if sys.argv[1:2] == ["--ddp-rank"]:
        if "--malloc-tuned" in sys.argv:  # the parent's thresholds (nlcap.alloc): exec resets
            from nlcap.alloc import keep_freed_memory

            keep_freed_memory()
        _ddp_rank(int(sys.argv[2]), int(sys.argv[3]), "--trainer-defaults" in sys.argv)
    else:
        print(json.dumps(run("--quick" in sys.argv), indent=1, sort_keys=True))
