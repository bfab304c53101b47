"""The labeller with glibc's own malloc thresholds against nlcap's (nlcap.alloc), side by side.

    python bench/malloc_ab.py [--rounds N] [--quick] [--json]

The setting is process-wide and cannot be undone (glibc's dynamic threshold is gone once
set), so each measurement runs in a fresh process: ``default`` and ``nlcap`` alternate for
``--rounds`` rounds (the order flips each round). Every process labels the same scenes: 1,500
SUMO scenes (seed 11; 300 with --quick), simulated once into an Arrow dataset (not timed),
with lanes and without, in one process and with 2 workers; and, where ``../shared/data/real``
is present, the Argoverse 1 sample (its 14 readable sequences, repeated to 700) and the
WOMD and ScenarioNet samples with their maps (repeated to 160 and 40 scenes). Figures are
trajectories per CPU second in one process (``time.process_time``, steadier than wall clock
on a shared machine), per wall second with 2 workers, best of 3 each; ``peak_mib`` is the
process's peak resident memory (VmHWM) at the end. Not a timed test: run it on a quiet
machine.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

CHILD = r"""
import json, sys, time
sys.path.insert(0, sys.argv[2])  # the nlcap this bench runs
sys.path.insert(0, sys.argv[3])  # bench/
from nlcap import alloc
if sys.argv[1] == "nlcap" and not alloc.keep_freed_memory():
    sys.exit("nlcap.alloc could not set the thresholds here (not glibc, or it refused them)")
from nlcap.annotation import synthetic as syn
from nlcap.data import load_scenes
import speed_annotate as sa
sumo = list(load_scenes(sys.argv[4]))
nomap = syn.SyntheticConfig(use_lanes=False)
cases = [("sumo", sumo, None, 1), ("sumo_nomap", sumo, nomap, 1), ("sumo_2_workers", sumo, None, 2)]
if sa.REAL.is_dir():
    for source, k in (("argoverse1", 50), ("womd", 160), ("scenarionet", 10)):
        if (sa.REAL / source).is_dir():
            cases.append((source, sa._real_scenes(source, sa.REAL) * k, None, 1))
    if (sa.REAL / "argoverse1").is_dir():
        cases.append(("argoverse1_2_workers", sa._real_scenes("argoverse1", sa.REAL) * 50, None, 2))
syn.describe(sumo[:50])
out = {}
for name, scenes, cfg, w in cases:
    n = sum(s.n_agents for s in scenes)
    clock = time.process_time if w == 1 else time.perf_counter
    best = float("inf")
    for _ in range(3):
        t = clock()
        syn.describe(scenes, cfg, workers=w)
        best = min(best, clock() - t)
    out[name] = round(n / best)
with open("/proc/self/status") as f:
    out["peak_mib"] = round(int(next(x for x in f if x.startswith("VmHWM:")).split()[1]) / 1024)
out["tuned"] = alloc.is_tuned()
print(json.dumps(out))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=None,
                    help="alternated rounds (default 3; 2 with --quick)")
    ap.add_argument("--quick", action="store_true", help="300 SUMO scenes, 2 rounds")
    ap.add_argument("--json", action="store_true", help="print every round as JSON")
    a = ap.parse_args(argv)
    rounds = a.rounds if a.rounds is not None else (2 if a.quick else 3)
    if rounds < 1:
        ap.error("--rounds must be at least 1")
    if not sys.platform.startswith("linux"):
        ap.error("glibc's malloc settings exist on Linux only")
    import nlcap
    from nlcap.sources.sumo import SimConfig, simulate_dataset

    root = str(Path(nlcap.__file__).resolve().parents[1])
    res: dict[str, list[dict]] = {"default": [], "nlcap": []}
    with tempfile.TemporaryDirectory() as tmp:
        ds = Path(tmp) / "sumo"
        simulate_dataset(SimConfig(scenes=300 if a.quick else 1500, seed=11, workers=2), ds)
        env = dict(os.environ, OMP_NUM_THREADS="1")
        env.pop("NLCAP_MALLOC", None)
        for r in range(rounds):
            for mode in (("default", "nlcap") if r % 2 == 0 else ("nlcap", "default")):
                p = subprocess.run([sys.executable, "-c", CHILD, mode, root, str(HERE), str(ds)],
                                   capture_output=True, text=True, env=env)
                if p.returncode:
                    raise RuntimeError(f"the {mode} child failed:\n{p.stderr[-3000:]}")
                got = json.loads(p.stdout.strip().splitlines()[-1])
                if got.pop("tuned") != (mode == "nlcap"):
                    raise RuntimeError(f"the {mode} child ran with the other setting")
                res[mode].append(got)
                print(f"[round {r + 1}, {mode}: {res[mode][-1]}]", file=sys.stderr)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"{'case':22s} {'default':>17s} {'nlcap.alloc':>17s} {'median ratio':>13s}")
    # the median of an even number of rounds is the upper one of the middle two
    for k in res["default"][0]:
        d = sorted(x[k] for x in res["default"])
        t = sorted(x[k] for x in res["nlcap"])
        print(f"{k:22s} {d[0]:>8,}-{d[-1]:<8,} {t[0]:>8,}-{t[-1]:<8,} "
              f"{t[len(t) // 2] / d[len(d) // 2]:13.2f}")
    print("(trajectories per CPU second in one process, per second with 2 workers; "
          "peak_mib: the process's peak resident MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
