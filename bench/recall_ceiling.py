"""How much token recall the synthetic labeller leaves to a model that knew the future.

    python bench/recall_ceiling.py [--quick] [--json] [--scenes N] [--seed S] [--data DIR]
                                   [--chain {paper,families}]

The paper's description chain picks one segment at random among those that start together
(e.g. ``MoveFast`` or ``LaneKeep`` when both span the whole future) and skips the ones that
overlap it. The reference description of an agent is therefore one draw among several, and
no predictor, however good, recalls the words of that one draw from a single sentence.

This bench labels the same scenes with the reference seed and with ``--draws`` other seeds
(the same filters, other random picks) and scores, against the reference, an *oracle* that
knows every agent's future exactly:

- ``single``: the oracle's one sentence is the most frequent of its draws (the best a most
  likely sentence can do);
- ``best_of_6``: the best of 6 other draws per agent (what ``token_recall@6`` of a model
  that sampled the labeller's distribution exactly would be);
- ``any_word``: every word any draw used, once each, as one sentence;
- ``sampled_precision``: the precision of those 6 draws against the reference (what
  ``token_precision_sampled`` of that exact sampler would be).

``--chain families`` scores the labeller's other chain (``SyntheticConfig(chain="families")``:
one chain per word family, concurrent words all kept), whose references are deterministic
but for rare ties within a family.

Recall is multiset, micro-averaged over described agents, as in ``nlcap evaluate``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter


def main(argv=None) -> int:
    from nlcap import metrics as M
    from nlcap.annotation.synthetic import CHAINS, SyntheticConfig, describe

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="300 scenes")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--scenes", type=int, default=0, help="scenes to simulate (default 1500)")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    ap.add_argument("--draws", type=int, default=7, help="other labeller seeds (default 7)")
    ap.add_argument("--data", default="", help="read a simulated dataset instead")
    ap.add_argument("--chain", choices=CHAINS, default="paper", help="the labeller's chain")
    a = ap.parse_args(argv)
    if a.draws < 6:
        ap.error("--draws must be at least 6 (best of 6)")
    t = time.perf_counter()
    if a.data:
        from nlcap.data import load_scenes

        scenes = list(load_scenes(a.data))
    else:
        from nlcap.sources.sumo import SimConfig, simulate

        n = a.scenes or (300 if a.quick else 1500)
        scenes = list(simulate(SimConfig(scenes=n, seed=a.seed, workers=2)))
    t_sim = time.perf_counter() - t
    cfg = SyntheticConfig(chain=a.chain)
    runs = [describe(scenes, cfg, seed=s) for s in range(a.draws + 1)]
    ref, single, best, anyw = [], [], [], []
    n_alt: Counter = Counter()
    for si in range(len(scenes)):
        for k, r0 in enumerate(runs[0][si]):
            if not r0:
                continue
            alts = [list(runs[s][si][k]) for s in range(1, a.draws + 1)]
            ref.append(list(r0))
            single.append(Counter(map(tuple, alts)).most_common(1)[0][0])
            best.append(alts[:6])
            anyw.append(sorted({w for alt in alts for w in alt}))
            n_alt[len({tuple(x) for x in [r0] + alts})] += 1
    res = {
        "chain": a.chain, "scenes": len(scenes), "described_agents": len(ref),
        "single": M.token_recall([list(x) for x in single], ref)[0],
        "best_of_6": M.token_recall_best_of(best, ref)[0],
        "any_word": M.token_recall(anyw, ref)[0],
        "sampled_precision": M.token_precision([x for b in best for x in b],
                                               [r for r, b in zip(ref, best) for _ in b])[0],
        "distinct_descriptions_per_agent": dict(sorted(n_alt.items())),
        "simulate_s": round(t_sim, 1), "seconds": round(time.perf_counter() - t, 1),
    }
    if a.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"{'oracle':17s} {'value':>6s}")
        keys = ("single", "best_of_6", "any_word", "sampled_precision")
        for k in keys:
            print(f"{k:17s} {res[k]:6.3f}")
        print(json.dumps({k: v for k, v in res.items() if k not in keys}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
