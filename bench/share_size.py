"""When ``describe(..., workers=2)`` gains: one process against two, by call size.

    python bench/share_size.py [--quick] [--json] [--dataset]

Labels the first n SUMO scenes (simulated once, not timed) and, where
``../shared/data/real`` is present, the WOMD and ScenarioNet samples repeated k times, in
one process and with 2 workers forced to fork whatever the size
(``synthetic.api._SHARE_AGENTS = 1``); best of a few runs each, wall clock. The ratio (one
process's time over the workers') shows from how many trajectories a pool pays for itself,
which is what ``_SHARE_AGENTS`` is set from. With ``--dataset`` the same for
``annotate_dataset`` (what ``nlcap annotate --workers 2`` runs: the workers read their rows
from the Arrow dataset too) on datasets of those scenes written once (not timed), forced
with ``synthetic.api._DS_SHARE_AGENTS = 1``: what ``_DS_SHARE_AGENTS`` is set from. Not a
timed test: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from speed_annotate import REAL, _best  # noqa: E402  (the labeller bench's timer and samples)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    ap.add_argument("--json", action="store_true", help="print a JSON list of rows")
    ap.add_argument("--dataset", action="store_true",
                    help="annotate_dataset on Arrow datasets (nlcap annotate), not describe")
    a = ap.parse_args(argv)
    from nlcap.annotation import synthetic as syn
    from nlcap.sources import get_reader
    from nlcap.sources.sumo import SimConfig, simulate

    if a.dataset:
        sizes = (150, 600, 1200) if a.quick else (150, 300, 600, 900, 1200, 2400)
    else:
        sizes = (40, 160, 320) if a.quick else (40, 80, 160, 320, 640, 1280)
    sim = list(simulate(SimConfig(scenes=max(sizes), seed=11, workers=2)))
    cases = [(f"sumo, {n} scenes", sim[:n]) for n in sizes]
    for source in ("womd", "scenarionet"):
        if (REAL / source).is_dir():
            scenes = list(get_reader(source).scenes(REAL / source))
            ks = (2, 8) if a.quick else (2, 4, 8, 16)
            if a.dataset:
                ks = tuple(4 * k for k in ks)
            cases += [(f"{source}, {k * len(scenes)} scenes", scenes * k) for k in ks]
    reps = 3 if a.quick else 5
    name_ = "_DS_SHARE_AGENTS" if a.dataset else "_SHARE_AGENTS"
    keep = getattr(syn.api, name_)
    setattr(syn.api, name_, 1)  # fork at any size
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            syn.describe(sim[:40])  # warm up
            for k, (name, batch) in enumerate(cases):
                if a.dataset:
                    from nlcap.data import load_scenes, write_scenes

                    write_scenes(batch, Path(tmp) / str(k))
                    ds = load_scenes(Path(tmp) / str(k))
                    t1 = _best(lambda: syn.annotate_dataset(ds), reps)
                    t2 = _best(lambda: syn.annotate_dataset(ds, workers=2), reps)
                else:
                    t1 = _best(lambda: syn.describe(batch), reps)
                    t2 = _best(lambda: syn.describe(batch, workers=2), reps)
                rows.append({"case": name, "trajectories": sum(s.n_agents for s in batch),
                             "one_process_ms": round(t1 * 1e3, 1),
                             "two_workers_ms": round(t2 * 1e3, 1), "ratio": round(t1 / t2, 2)})
    finally:
        setattr(syn.api, name_, keep)
    if a.json:
        print(json.dumps(rows, indent=1))
    else:
        print(f"{'case':22s} {'trajectories':>12s} {'1 process ms':>12s} {'2 workers ms':>12s}"
              f" {'ratio':>6s}")
        for r in rows:
            print(f"{r['case']:22s} {r['trajectories']:12d} {r['one_process_ms']:12.1f} "
                  f"{r['two_workers_ms']:12.1f} {r['ratio']:6.2f}")
        what = "annotate_dataset forks where each worker gets" if a.dataset else \
            "the labeller forks where each share holds"
        print(f"({what} {keep} trajectories or more)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
