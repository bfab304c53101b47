"""Where one training step of ``ours`` spends its time (CPU, one thread).

``python bench/train_breakdown.py [--batches 32 128] [--variant ours] [--steps 5] [--json]
[--backward] [--trainer-defaults]``

The step is the one ``train_agents_per_s`` times in ``bench/speed_model.py`` (min-of-N ADE +
caption cross-entropy + GAN term, N = 6, backward, Adam; the bench's scenes, 4 agents each,
paper-sized model, untrained); with ``--trainer-defaults`` the one
``train_agents_per_s_trainer_defaults_1thread`` times (the model as ``nlcap train`` builds
it: teacher forcing 0.9, description dropout 0.1, dropout 0.2). The forward is split by timing the model's parts where they
are called (encoder, sentence generator free-running and teacher-forced, the language
context's start, the decoder rollout, the discriminator); ``forward other`` is the rest of
the forward (losses, frames, glue). Backward and the optimiser step are timed whole. Mean
milliseconds per step after two warm-up steps; on a shared machine compare the columns of
one run, not figures of different runs.

Run at two batch sizes it also says how much of the step is per-call overhead: if agents
per second barely grow with the batch, the time goes into arithmetic that scales with the
rows, not into launching many small operations.

``--backward`` splits the backward by the forward part that recorded each autograd node
(under the profiler: its ``sequence_nr`` links a backward node to the forward operation
that made it), with the three costliest node types of each part. The profiler slows
every operation, so read the shares, not the milliseconds.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

PARTS = (("encoder", "encoder", "forward"), ("generator, sampled", "sentence", "sample"),
         ("generator, teacher-forced", "sentence", "forward"),
         ("context start", "decoder.context", "start"), ("decoder rollout", "decoder", "forward"),
         ("discriminator", "discriminator", "forward"))


def _part(model, path: str):
    """``model.<path>`` (dotted), or None where the variant has no such part."""
    obj = model
    for name in path.split("."):
        obj = getattr(obj, name, None)
    return obj


def _timed(obj, name: str, label: str, acc: dict[str, float]) -> None:
    f = getattr(obj, name)

    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            acc[label] = acc.get(label, 0.0) + time.perf_counter() - t

    setattr(obj, name, wrapper)  # an instance attribute: the class is untouched


def _model(batch_scenes: int, variant: str, trainer_defaults: bool):
    """The untrained model in training mode and the bench batch: the model's own defaults,
    or (``trainer_defaults``) the settings ``nlcap train`` gives it (teacher forcing 0.9,
    description dropout 0.1, dropout 0.2)."""
    import torch

    from speed_model import _bench_batch, _trainer_model

    from nlcap.model import NlcapModel

    vocab, cfg, batch = _bench_batch(batch_scenes)
    if trainer_defaults:
        model = _trainer_model(vocab, variant)
    else:
        torch.manual_seed(0)
        model = NlcapModel(type(cfg).for_vocabulary(vocab, variant), vocab=vocab)
    return model.train(), batch


def breakdown(batch_scenes: int, variant: str = "ours", steps: int = 5,
              trainer_defaults: bool = False) -> dict[str, float]:
    import torch

    model, batch = _model(batch_scenes, variant, trainer_defaults)
    acc: dict[str, float] = {}
    for label, path, meth in PARTS:
        obj = _part(model, path)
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


def backward_by_part(batch_scenes: int, variant: str = "ours", steps: int = 2,
                     trainer_defaults: bool = False
                     ) -> dict[str, tuple[float, dict[str, float]]]:
    """Backward milliseconds per step by forward part (see the module docs):
    ``{part: (ms, {node type: ms})}``."""
    import collections

    import torch
    from torch.profiler import ProfilerActivity, profile, record_function

    model, batch = _model(batch_scenes, variant, trainer_defaults)
    parts = PARTS + (("decoder: context steps", "decoder.context", "step"),)
    for label, path, meth in parts:
        obj = _part(model, path)
        if obj is None:
            continue
        f = getattr(obj, meth)

        def wrapper(*a, _f=f, _label=label, **k):
            with record_function("part:" + _label):
                return _f(*a, **k)

        setattr(obj, meth, wrapper)  # instance attributes: the classes are untouched
    opt = torch.optim.Adam(model.generator_parameters(), 1e-3)

    def step():
        lo = model.compute_losses(batch, 6)
        opt.zero_grad()
        lo.total.backward()
        opt.step()

    for _ in range(2):
        step()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            step()
    events = prof.events()

    def part_of(e):  # the innermost part around a forward operation
        while e is not None and not e.name.startswith("part:"):
            e = e.cpu_parent
        return e.name[5:] if e is not None else "forward other"

    made = {}
    for e in events:
        if e.sequence_nr >= 0 and not e.name.startswith("autograd::"):
            made.setdefault(e.sequence_nr, part_of(e))
    total: collections.Counter = collections.Counter()
    kinds: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    prefix = "autograd::engine::evaluate_function: "
    for e in events:
        if not e.name.startswith(prefix):
            continue
        seq = next((c.sequence_nr for c in e.cpu_children if c.sequence_nr >= 0), -1)
        part = made.get(seq, "gradient accumulation" if "AccumulateGrad" in e.name else "?")
        ms = e.cpu_time_total / 1000.0 / steps
        total[part] += ms
        kinds[part][e.name[len(prefix):]] += ms
    name = {"decoder rollout": "decoder rollout, but its context steps (LSTM cell, output)"}
    return {name.get(p, p): (t, dict(kinds[p].most_common(3))) for p, t in total.most_common()}


def main(argv=None) -> int:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=[32, 128],
                   help="batch sizes in scenes (default 32 128)")
    p.add_argument("--variant", default="ours")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--json", action="store_true")
    p.add_argument("--backward", action="store_true",
                   help="split the backward by forward part (under the profiler)")
    p.add_argument("--trainer-defaults", action="store_true",
                   help="the model as `nlcap train` builds it (teacher forcing 0.9, description "
                        "dropout 0.1, dropout 0.2) instead of the model's own defaults")
    a = p.parse_args(argv)
    td = a.trainer_defaults
    torch.set_num_threads(1)
    if a.backward:
        res = {str(b): backward_by_part(b, a.variant, trainer_defaults=td) for b in a.batches}
        if a.json:
            print(json.dumps(res, indent=1))
            return 0
        for b, parts in res.items():
            tot = sum(t for t, _ in parts.values())
            print(f"| backward of {a.variant}, batch {b}, by forward part | ms (profiled) "
                  "| share | costliest nodes (ms) |")
            print("|---|---|---|---|")
            for part, (t, kinds) in parts.items():
                top = ", ".join(f"{k} {v:.1f}" for k, v in kinds.items())
                print(f"| {part} | {t:.1f} | {t / tot:.0%} | {top} |")
            print(f"| total | {tot:.1f} | | |")
        return 0
    res = {str(b): breakdown(b, a.variant, a.steps, td) for b in a.batches}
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
