"""``nlcap convert``: bring a real dataset on disk into an nlcap scene dataset.

    nlcap convert --source NAME PATH --out DIR [--skip-bad] [--report FILE] [--workers K]
                  [--past P --future F --stride S] [--map XML] [--overwrite] [--json]

Bad input stops the run with one line naming the file, the record or row, and what is
wrong (exit 1); with ``--skip-bad`` such items are skipped, counted and listed in the
report (``--report x.json`` or ``x.csv``). The summary always has read = converted + skipped.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from ..cli import CommandError, UsageError, dumps_json, nonneg_int, positive_int
from . import READERS, get_reader
from .common import BadInput, BadItem, Window, convert

SHOW_SKIPPED = 5


def register(sub: Any) -> None:
    names = sorted(READERS)
    p = sub.add_parser(
        "convert",
        help="convert a real dataset (Argoverse 1/2, WOMD, ScenarioNet, ETH/UCY) to scenes",
        description="Read a dataset from disk and write an nlcap scene dataset. Sources: "
                    + "; ".join(f"{n}: {READERS[n].title}" for n in names) + ".",
    )
    p.add_argument("path", metavar="PATH", help="a file or a folder of the source's files")
    p.add_argument("--source", required=True, choices=names, help="which reader")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder to write")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip bad items (listed in the report) instead of stopping")
    p.add_argument("--report", metavar="FILE",
                   help="write every skipped item with its reason (.json or .csv)")
    p.add_argument("--workers", type=positive_int, default=1, metavar="K",
                   help="parallel worker processes over files (default 1)")
    p.add_argument("--past", type=positive_int, metavar="P",
                   help="observed steps per window (default: the dataset's protocol)")
    p.add_argument("--future", type=nonneg_int, metavar="F",
                   help="future steps per window (default: the dataset's protocol)")
    p.add_argument("--stride", type=positive_int, metavar="S",
                   help="steps between window starts (default: one window per log; "
                        "eth_ucy: 1)")
    p.add_argument("--map", metavar="XML",
                   help="argoverse1 only: a *_vector_map.xml file or a folder of them")
    p.add_argument("--map-radius", type=float, default=80.0, metavar="M",
                   help="argoverse1: lanes within M metres of the focal agent at t = 0 "
                        "(default 80)")
    p.add_argument("--step-tolerance", type=float, metavar="R",
                   help="argoverse1: a sequence whose median step is off 0.1 s by more than "
                        "R x 0.1 s is bad input (default 0.1; inf keeps every sequence)")
    p.add_argument("--min-complete", type=positive_int, metavar="N",
                   help="eth_ucy: pedestrians observed at all window steps a window needs "
                        "(default 1; Social-GAN used 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing DIR")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..data import DatasetError

    reader = get_reader(args.source)
    options: dict[str, Any] = {}
    if args.map is not None:
        if args.source != "argoverse1":
            raise UsageError(f"--map is for --source argoverse1 (the {args.source} files "
                             "carry their own map)")
        options["map"] = args.map
        options["map_radius"] = float(args.map_radius)
    if args.step_tolerance is not None:
        if args.source != "argoverse1":
            raise UsageError("--step-tolerance is for --source argoverse1")
        if not args.step_tolerance >= 0:
            raise UsageError(f"--step-tolerance must be >= 0, got {args.step_tolerance}")
        options["step_tolerance"] = float(args.step_tolerance)
    if args.min_complete is not None:
        if args.source != "eth_ucy":
            raise UsageError("--min-complete is for --source eth_ucy")
        options["min_complete"] = int(args.min_complete)
    try:
        window = Window(args.past, args.future, args.stride)
    except ValueError as e:
        raise UsageError(str(e)) from None
    t = time.perf_counter()
    try:
        rep = convert(reader, args.path, args.out, window=window, skip_bad=args.skip_bad,
                      workers=args.workers, options=options, overwrite=args.overwrite,
                      report_path=args.report)
    except BadItem as e:  # one bad item, without --skip-bad
        raise CommandError(f"{e} (use --skip-bad to skip bad items and report them)") from None
    except BadInput as e:  # the path itself (missing, no files of the source's kind)
        raise CommandError(str(e)) from None
    except DatasetError as e:
        raise CommandError(str(e)) from None
    except OSError as e:
        raise CommandError(f"{getattr(e, 'filename', '') or args.path}: {e.strerror or e}") \
            from None
    secs = time.perf_counter() - t
    s = rep.summary()
    s["out"] = str(args.out)
    s["seconds"] = round(secs, 3)
    if args.json:
        print(dumps_json(s, indent=1))
    else:
        kind = reader.item_kind
        print(f"{args.source}: read {s['read']} {kind}{'' if s['read'] == 1 else 's'}: "
              f"{s['converted']} converted, "
              f"{s['skipped']} skipped ({s['skipped_bad']} bad, {s['skipped_unusable']} "
              f"unusable); {s['scenes']} scenes ({s['windows_skipped']} windows without a "
              f"focal agent) -> {args.out} in {secs:.1f} s")
        for note in s["run_notes"]:
            print(f"note: {note}")
        for note, n in s["notes"].items():
            print(f"note: {n} {kind}(s): {note}")
    if rep.skipped:
        for item in rep.skipped[:SHOW_SKIPPED]:
            print(f"skipped ({item['kind']}): {item['reason']}", file=sys.stderr)
        more = len(rep.skipped) - SHOW_SKIPPED
        if more > 0:
            print(f"... and {more} more skipped" + (f" (all in {args.report})" if args.report
                                                    else " (list them with --report FILE)"),
                  file=sys.stderr)
    return 0
