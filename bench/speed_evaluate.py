"""Speed of ``nlcap evaluate`` (:func:`nlcap.evaluate.evaluate`) on simulated scenes, CPU.

Simulates SUMO windows (500 with --quick, else 3000), labels them with the synthetic
language, and times :func:`nlcap.evaluate.evaluate` in process, after a warm-up (no process
start, imports or checkpoint loading), of a paper-sized ``ours`` model (synthetic
vocabulary, untrained weights: its sentences are longer and name agents more often than a
trained model's, so the decoding work is not the same) over every scene: the N = 6
samples, the most likely sentence, the conditioned and the all-``<pad>`` samples, both min
conventions, KDE entropy (both modes), KDE NLL, token recall and precision, the per-token
breakdown, and the described agents decoded from their reference and from the empty
description. One torch thread (the CLI's default).

- ``evaluate_agents_per_s``: evaluated agents per second of wall clock;
- ``evaluate_s_per_10k_agents``: the same as seconds for 10,000 agents (goal: under 60);
- ``evaluate_cv_agents_per_s``: constant velocity, the same metrics without a model.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import time
from pathlib import Path


def run(quick: bool) -> dict[str, float]:
    import torch

    from nlcap.cli import main as nlcap
    from nlcap.data import load_scenes
    from nlcap.evaluate import evaluate
    from nlcap.model import NlcapModel
    from nlcap.vocab.base import SyntheticVocabulary

    torch.set_num_threads(1)
    n = 500 if quick else 3000
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "sumo"
        with contextlib.redirect_stdout(io.StringIO()):  # keep the bench's own output clean
            assert nlcap(["simulate", "--scenes", str(n), "--seed", "3", "--workers", "2",
                          "--out", str(d), "--no-progress"]) == 0
            assert nlcap(["annotate", str(d), "--seed", "3"]) == 0
        ds = load_scenes(d)
        torch.manual_seed(0)
        model = NlcapModel.for_vocabulary(SyntheticVocabulary(), "ours").eval()
        evaluate(ds, model, split="all", max_scenes=16)  # warm-up
        t = time.perf_counter()
        res = evaluate(ds, model, split="all")
        dt = time.perf_counter() - t
        t = time.perf_counter()
        cv = evaluate(ds, None, split="all")
        dt_cv = time.perf_counter() - t
    return {"evaluate_agents": float(res["agents"]),
            "evaluate_agents_per_s": res["agents"] / dt,
            "evaluate_s_per_10k_agents": 1e4 * dt / res["agents"],
            "evaluate_cv_agents_per_s": cv["agents"] / dt_cv}
