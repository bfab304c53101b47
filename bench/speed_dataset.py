"""Speed of reading a dataset back and of turning it into training batches (run by
bench/speed.py, or alone).

    python bench/speed_dataset.py [--quick]

Simulates SUMO scenes once (not timed), writes and labels them as ``nlcap simulate`` and
``nlcap annotate`` do, then times, best of 3, one thread:

``dataset_scenes_per_s``          ``SceneDataset.scenes`` over every scene (the column-wise
                                  decoder that iteration, ``nlcap train`` and ``nlcap
                                  evaluate`` use)
``dataset_scenes_per_s_rowwise``  ``[ds[i] for i in ...]``: one row at a time (the way every
                                  scene was read before), beside it for the ratio
``collate_scenes_per_s``          :func:`nlcap.data.collate` of those scenes in chunks of 256
``trainer_cache_scenes_per_s``    what ``nlcap train`` does before its first step: the
                                  reference descriptions of every scene (``TokenSource``)
                                  and the collated cache (``ArrayCache``)
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path


def _best(fn, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def run(quick: bool) -> dict[str, float]:
    import torch

    from nlcap.cli import main as nlcap
    from nlcap.data import collate, load_scenes
    from nlcap.model import NlcapConfig
    from nlcap.sources.sumo import SimConfig, simulate_dataset
    from nlcap.train import ArrayCache, TokenSource
    from nlcap.vocab.base import SyntheticVocabulary

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "ds"
            simulate_dataset(SimConfig(scenes=300 if quick else 1500, seed=3, workers=2), path)
            with contextlib.redirect_stdout(sys.stderr):  # stdout is for the figures
                if nlcap(["annotate", str(path)]) != 0:
                    raise RuntimeError(f"nlcap annotate {path} failed")
            ds = load_scenes(path)
            k = len(ds)
            idx = list(range(k))
            vocab = SyntheticVocabulary()
            bcfg = NlcapConfig.for_vocabulary(vocab, "ours").batch_config()
            scenes = ds.scenes(idx)
            # alternate the two decoders so that both see the same machine
            col = row = float("inf")
            for _ in range(3):
                col = min(col, _best(lambda: ds.scenes(idx), 1))
                row = min(row, _best(lambda: [ds[i] for i in idx], 1))
            tc = _best(lambda: [collate(scenes[j: j + 256], bcfg) for j in range(0, k, 256)])

            def cache():
                tok = TokenSource(ds, vocab, 10, bcfg.max_agents)
                ArrayCache(ds, idx, bcfg, tok)

            tt = _best(cache)
    finally:
        torch.set_num_threads(n)
    return {"dataset_scenes_per_s": k / col, "dataset_scenes_per_s_rowwise": k / row,
            "collate_scenes_per_s": k / tc, "trainer_cache_scenes_per_s": k / tt,
            "dataset_bench_scenes": float(k)}


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=1))
