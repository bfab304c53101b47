"""Speed benchmarks: prints a table, or with --json a flat JSON object of figures.

Each area of nlcap contributes a module ``bench/speed_<area>.py`` with a function
``run(quick: bool) -> dict[str, float]``; this script runs them all (or those named with
--only) and prints their figures side by side. Not a timed test: run it on a quiet machine.
Like the ``nlcap`` command, it first raises glibc's malloc thresholds (:mod:`nlcap.alloc`);
``--malloc default`` leaves the C library's own.

    python bench/speed.py [--quick] [--json] [--only sumo,annotate] [--malloc default]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", HERE / f"speed_{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true",
                    help="small sizes (3.4 minutes on the project's 2-core machine, 2026-12-21)")
    ap.add_argument("--json", action="store_true", help="print one flat JSON object")
    ap.add_argument("--only", default="", help="comma-separated areas (default: all)")
    ap.add_argument("--malloc", choices=["nlcap", "default"], default="nlcap",
                    help="nlcap: glibc's thresholds as the nlcap command sets them "
                         "(nlcap.alloc); default: the C library's own")
    a = ap.parse_args(argv)
    if a.malloc == "nlcap":
        from nlcap.alloc import keep_freed_memory

        tuned = keep_freed_memory()
    else:
        tuned = False
    print(f"[malloc thresholds: {'nlcap.alloc' if tuned else 'the C library default'}]",
          file=sys.stderr)
    areas = sorted(p.stem[len("speed_"):] for p in HERE.glob("speed_*.py"))
    if a.only:
        want = a.only.split(",")
        unknown = set(want) - set(areas)
        if unknown:
            ap.error(f"unknown areas {sorted(unknown)}; have {areas}")
        areas = want
    figures: dict[str, float] = {}
    for area in areas:
        t = time.perf_counter()
        res = load(area).run(a.quick)
        figures.update(res)
        print(f"[{area}: {time.perf_counter() - t:.1f} s]", file=sys.stderr)
    if a.json:
        print(json.dumps(figures, indent=1, sort_keys=True))
    else:
        w = max((len(k) for k in figures), default=10)
        print(f"{'figure'.ljust(w)}  value")
        for k in sorted(figures):
            v = figures[k]
            print(f"{k.ljust(w)}  {v:,.3f}" if isinstance(v, float) else f"{k.ljust(w)}  {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
