"""The trainer's default step on batches of a real dataset against the bench's (CPU, one thread).

    python bench/real_batch_step.py --data DIR [--batches 4] [--scenes 32] [--reps 6] [--json]

``DIR`` is an annotated dataset (``nlcap simulate`` + ``nlcap annotate``, or a converted
source with its descriptions). Its first ``--batches`` batches of ``--scenes`` consecutive
scenes, with their stored descriptions, and as many copies of the bench's batch
(``bench/speed_model.py``: 4 agents in every scene, descriptions of the label mix) are
trained in turn, in one process, by the model ``nlcap train`` builds by default (teacher
forcing 0.9, description dropout 0.1, dropout 0.2; min-of-N ADE with N = 6, caption loss,
GAN term, backward, Adam). Each batch's best step of ``--reps`` counts.

Per kind of batch it prints agents per agent slot (the decoder steps every slot), the
token encoder's re-encoded suffixes (the longest, and the share of its LSTM row-steps
that are padding), and agents per second. On a shared machine compare the two rows of one
run, not figures of different runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="an annotated scene dataset")
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--scenes", type=int, default=32, help="scenes per batch")
    p.add_argument("--reps", type=int, default=6)
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from speed_model import _bench_data, _trainer_model

    from nlcap.annotation.cli import COLUMN
    from nlcap.annotation.synthetic import description_ids
    from nlcap.data import SceneDataset, collate
    from nlcap.model import NlcapConfig
    from nlcap.model.decoder import LanguageContext

    for name in ("batches", "scenes", "reps"):
        if getattr(a, name) < 1:
            p.error(f"--{name} must be at least 1, got {getattr(a, name)}")
    from nlcap.data import DatasetError

    try:
        ds = SceneDataset(a.data)
    except DatasetError as e:
        p.error(str(e))
    n = a.batches * a.scenes
    if len(ds) < n:
        p.error(f"{a.data} has {len(ds)} scenes, {a.batches} batches of {a.scenes} need {n}")
    if COLUMN not in ds.hf.column_names:
        p.error(f"{a.data} has no '{COLUMN}' column: run nlcap annotate {a.data} first")
    vocab, bscenes, btoks = _bench_data(a.scenes)
    cfg = NlcapConfig.for_vocabulary(vocab, "ours").batch_config()
    scenes = ds.scenes(range(n))
    descs = ds.hf[COLUMN][:n]
    real = [collate(scenes[i:i + a.scenes], cfg,
                    [description_ids(s, d, vocab) for s, d in
                     zip(scenes[i:i + a.scenes], descs[i:i + a.scenes])])
            for i in range(0, n, a.scenes)]
    kinds = {"bench": [collate(bscenes, cfg, btoks)] * a.batches, "real": real}

    model = _trainer_model(vocab).train()
    opt = torch.optim.Adam(model.generator_parameters(), 1e-3)
    suffix: list[tuple[int, float]] = []  # (longest suffix, padding share) per forward
    plain = LanguageContext._suffixes

    def recorded(self, st):
        d = plain(self, st)
        steps, rows, _ = d["shape"]
        pad_dest = st["emb"].shape[0] * st["emb"].shape[1] * st["emb"].shape[2]
        used = int((d["dest"] < pad_dest).sum())
        suffix.append((steps, 1.0 - used / max(1, steps * rows)))
        return d

    def step(batch):
        torch.manual_seed(0)
        loss = model.compute_losses(batch, 6).total
        opt.zero_grad()
        loss.backward()
        opt.step()

    LanguageContext._suffixes = recorded
    try:
        stats = {}
        for k, bs in kinds.items():
            suffix.clear()
            for b in bs:
                step(b)  # warm-up, and the suffix statistics
            stats[k] = (max(s for s, _ in suffix) if suffix else 0,
                        sum(f for _, f in suffix) / max(1, len(suffix)))
    finally:
        LanguageContext._suffixes = plain
    best = {k: [float("inf")] * a.batches for k in kinds}
    for _ in range(a.reps):
        for k, bs in kinds.items():  # the two kinds alternate
            for i, b in enumerate(bs):
                t = time.perf_counter()
                step(b)
                best[k][i] = min(best[k][i], time.perf_counter() - t)
    out = {}
    for k, bs in kinds.items():
        agents = sum(float(b.agent_mask.sum()) for b in bs)
        slots = sum(b.agent_mask.numel() for b in bs)
        out[k] = {"agents": agents, "agents_per_slot": round(agents / slots, 3),
                  "longest_suffix": stats[k][0], "suffix_padding": round(stats[k][1], 3),
                  "step_ms": round(1e3 * sum(best[k]) / a.batches, 1),
                  "agents_per_s": round(agents / sum(best[k]), 1)}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{'batch':6s} {'agents':>7s} {'per slot':>8s} {'suffix':>6s} {'padding':>7s} "
          f"{'step ms':>8s} {'agents/s':>9s}")
    for k, r in out.items():
        print(f"{k:6s} {r['agents']:7.0f} {r['agents_per_slot']:8.3f} {r['longest_suffix']:6d} "
              f"{r['suffix_padding']:7.3f} {r['step_ms']:8.1f} {r['agents_per_s']:9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
