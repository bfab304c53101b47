"""Where one training step of ``ours`` spends its time (CPU, one thread).

``python bench/train_breakdown.py [--batches 32 128] [--variant ours] [--steps 5] [--json]``

The step is the one ``train_agents_per_s`` times in ``bench/speed_model.py`` (min-of-N ADE +
caption cross-entropy + GAN term, N = 6, backward, Adam; the bench's scenes, 4 agents each,
paper-sized model, untrained). The forward is split by timing the model's parts where they
are called (encoder, sentence generator free-running and teacher-forced, the language
context's start, the decoder rollout, the discriminator); ``forward other`` is the rest of
the forward (losses, frames, glue). Backward and the optimiser step are timed whole. Mean
milliseconds per step after two warm-up steps; on a shared machine compare the columns of
one run, not figures of different runs.

Run at two batch sizes it also says how much of the step is per-call overhead: if agents
per second barely grow with the batch, the time goes into arithmetic that scales with the
rows, not into launching many small operations.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

PARTS = (("encoder", "encoder", "forward"), ("generator, sampled", "sentence", "sample"),
         ("generator, teacher-forced", "sentence", "forward"),
         ("context start", "decoder.context", "start"), ("decoder rollout", "decoder", "forward"),
         ("discriminator", "discriminator", "forward"))


def _timed(obj, name: str, label: str, acc: dict[str, float]) -> None:
    f = getattr(obj, name)

    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            acc[label] = acc.get(label, 0.0) + time.perf_counter() - t

    setattr(obj, name, wrapper)  # an instance attribute: the class is untouched


def breakdown(batch_scenes: int, variant: str = "ours", steps: int = 5) -> dict[str, float]:
    import torch

    from speed_model import MIX, bench_scenes

    from nlcap.data import collate
    from nlcap.model import NlcapConfig, NlcapModel
    from nlcap.vocab.base import SyntheticVocabulary

    vocab = SyntheticVocabulary()
    scenes = bench_scenes(batch_scenes)
    rng = np.random.default_rng(1)
    toks = [np.array([vocab.encode(MIX[rng.integers(len(MIX))], max_len=10) for _ in range(4)])
            for _ in scenes]
    cfg = NlcapConfig.for_vocabulary(vocab, variant)
    batch = collate(scenes, cfg.batch_config(), toks)
    torch.manual_seed(0)
    model = NlcapModel(cfg, vocab=vocab).train()
    acc: dict[str, float] = {}
    for label, path, meth in PARTS:
        obj = model
        for part in path.split("."):
            obj = getattr(obj, part, None)
        if obj is not None:
            _timed(obj, meth, label, acc)
    opt = torch.optim.Adam(model.generator_parameters(), 1e-3)

    def step():
        t0 = time.perf_counter()
        lo = model.compute_losses(batch, 6)
        t1 = time.perf_counter()
        opt.zero_grad()
        lo.total.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        for k, v in (("forward", t1 - t0), ("backward", t2 - t1), ("optimiser", t3 - t2)):
            acc[k] = acc.get(k, 0.0) + v

    for _ in range(2):
        step()
    acc.clear()
    for _ in range(steps):
        step()
    out = {k: v / steps * 1000.0 for k, v in acc.items()}
    out["forward other"] = out["forward"] - sum(out.get(p[0], 0.0) for p in PARTS)
    out["step"] = out["forward"] + out["backward"] + out["optimiser"]
    agents = float(batch.agent_mask.sum())
    out["agents"] = agents
    out["agents_per_s"] = agents / (out["step"] / 1000.0)
    return out


def main(argv=None) -> int:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[32, 128],
                   help="batch sizes in scenes (default 32 128)")
    p.add_argument("--variant", default="ours")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    res = {str(b): breakdown(b, a.variant, a.steps) for b in a.batches}
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    labels = [p[0] for p in PARTS] + ["forward other", "forward", "backward", "optimiser", "step"]
    head = " | ".join(f"batch {b} (ms)" for b in a.batches)
    print(f"| {a.variant}, one thread | {head} |")
    print("|---|" + "---|" * len(a.batches))
    for lab in labels:
        cells = " | ".join(f"{res[str(b)].get(lab, float('nan')):.1f}" for b in a.batches)
        print(f"| {lab} | {cells} |")
    cells = " | ".join(f"{res[str(b)]['agents_per_s']:.0f}" for b in a.batches)
    print(f"| agents per second | {cells} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
