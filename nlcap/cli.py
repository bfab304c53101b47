"""The ``nlcap`` command line. Each area registers its own subcommands.

Errors a user can cause (bad arguments, bad files) are printed as one line,
``nlcap: error: ...``, with exit code 2 for bad arguments and 1 for bad input or a failing
tool; never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from typing import Any, Sequence

from . import __version__

# Modules with a ``register(subparsers)`` function, in help order.
COMMAND_MODULES = [
    "nlcap.commands",  # simulate, info, demo
    "nlcap.run_cli",  # train, evaluate, table, sample
    "nlcap.sources.cli",  # convert (readers issue)
    "nlcap.annotation.cli",  # annotate, stats (synthetic language issue)
    "nlcap.vocab.cli",  # captions import/write, vocab build (natural-language issue)
]


class UsageError(Exception):
    """Nonsense arguments: exit code 2."""


class CommandError(Exception):
    """Bad input or a failing tool: exit code 1."""


def dumps_json(obj: Any, **kw: Any) -> str:
    """``json.dumps`` of results as strict JSON: NaN and infinities (a metric with nothing to
    average, e.g. ``token_precision`` when every most likely sentence is empty) become
    ``null``, which every JSON reader accepts (Python's bare ``NaN`` is not JSON)."""

    def clean(o):
        if isinstance(o, float):
            return o if math.isfinite(o) else None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if type(o).__module__ == "numpy" and getattr(o, "ndim", None) == 0:  # numpy scalars
            return clean(o.item())
        return o

    return json.dumps(clean(obj), allow_nan=False, **kw)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nlcap",
        description="Trajectory prediction with linguistic representations.",
    )
    p.add_argument("--version", action="version", version=f"nlcap {__version__}")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch CPU threads (default 1, or OMP_NUM_THREADS when set: the models "
                        "are small, and threads spinning against each other on a shared "
                        "machine made training 20x slower when measured)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _set_threads(args.threads)
    from .alloc import keep_freed_memory

    keep_freed_memory()  # freed arrays reused, not faulted in again (NLCAP_MALLOC=default: off)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    from .data import DatasetError
    from .scene import SceneError

    try:
        rc = args.func(args)
    except UsageError as e:
        print(f"nlcap {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (CommandError, DatasetError, SceneError) as e:
        print(f"nlcap {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("nlcap: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `nlcap ... --json | head`
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return int(rc or 0)


def open_dataset(path):
    """Load a scene dataset for a command: a missing or bad folder is a one-line error."""
    from pathlib import Path

    from .data import DatasetError, load_scenes

    if not Path(path).exists():
        raise CommandError(f"{path}: no such dataset directory")
    try:
        return load_scenes(path)
    except DatasetError as e:
        raise CommandError(str(e)) from None


def _set_threads(n: int | None) -> None:
    """Before torch is imported, OMP_NUM_THREADS decides; afterwards torch.set_num_threads."""
    import os

    if n is None and "OMP_NUM_THREADS" in os.environ:
        return
    n = n or 1
    os.environ["OMP_NUM_THREADS"] = str(n)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def positive_float(text: str) -> float:
    """A finite number above 0 (argparse type)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (v > 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive finite number, got {text}")
    return v


def nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {v}")
    return v
