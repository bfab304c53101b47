"""The C allocator's settings for nlcap's array-heavy passes (glibc only).

The labeller allocates and frees arrays of hundreds of kilobytes to hundreds of megabytes
in every chunk. glibc serves blocks above ``M_MMAP_THRESHOLD`` with a fresh ``mmap`` and
returns them on ``free``; the threshold starts at 128 KiB and rises on its own, up to
32 MiB, as such blocks are freed, and the top of the heap beyond ``M_TRIM_THRESHOLD``
(twice the mmap threshold) goes back to the system. Each array made again then costs the
kernel a page fault and a zeroed page for every page it touches (4 KiB, or 2 MiB with
transparent huge pages): 40,000-55,000 faults per labelling of 700 Argoverse 1 sequences.
With both thresholds set, freed blocks stay in the heap and the next chunk reuses them.
``python bench/malloc_ab.py`` measures the effect side by side; README.md (Speed) has the
figures.

The price is that memory freed by a pass stays with the process (its resident size stays
near its peak, which the pass reached anyway) until the process ends. The setting is
process-wide, so the library never makes it on its own: the ``nlcap`` command and
``python -m nlcap.train`` (torchrun) call :func:`keep_freed_memory` at start
(``NLCAP_MALLOC=default`` turns that off), and a program that calls the library can call
it too. Processes started afresh (``spawn``, ``exec``) do not inherit it; forked ones do.
"""

from __future__ import annotations

import os
import sys

#: blocks at least this large still get their own mmap (and go back to the system on free)
MMAP_THRESHOLD = 256 << 20
#: the most that glibc before 2.35 accepts (``DEFAULT_MMAP_THRESHOLD_MAX``): tried where it
#: refuses ``MMAP_THRESHOLD``
MMAP_THRESHOLD_OLD_GLIBC = 32 << 20
#: free memory at the top of the heap beyond this is given back to the system
TRIM_THRESHOLD = 1 << 30

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3
_INT_MAX = 2**31 - 1  # mallopt takes a C int

_applied = False


def _load_mallopt():
    """glibc's ``mallopt``, or None where the C library is not glibc or ctypes is missing."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.gnu_get_libc_version  # only glibc has it  # noqa: B018
        mallopt = libc.mallopt
    except (ImportError, OSError, AttributeError):
        return None
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return mallopt


def keep_freed_memory(mmap_threshold: int | None = None,
                      trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Set glibc's mmap and trim thresholds (bytes) for this process and the processes it
    forks later. ``mmap_threshold`` None: ``MMAP_THRESHOLD``, or where glibc refuses it
    (before 2.35, anything above 32 MiB) ``MMAP_THRESHOLD_OLD_GLIBC``. True where both
    are set; False, with nothing changed, where the C library is not glibc (macOS, Windows,
    musl), where glibc refuses the mmap threshold, or where the environment variable
    ``NLCAP_MALLOC`` is ``default``. The trim threshold is set only once the mmap one is:
    setting either turns glibc's own adjustment off for good. Calling it again is
    harmless."""
    global _applied
    tries = [MMAP_THRESHOLD, MMAP_THRESHOLD_OLD_GLIBC] if mmap_threshold is None \
        else [mmap_threshold]
    for name, v in [("mmap_threshold", t) for t in tries] + [("trim_threshold",
                                                               trim_threshold)]:
        if not 0 < int(v) <= _INT_MAX:
            raise ValueError(f"{name} must be from 1 to {_INT_MAX} bytes (a C int), "
                             f"got {v}")
    if os.environ.get("NLCAP_MALLOC", "").strip().lower() == "default":
        return False
    if not sys.platform.startswith("linux"):
        return False
    mallopt = _load_mallopt()
    if mallopt is None:
        return False
    if not any(mallopt(_M_MMAP_THRESHOLD, int(t)) == 1 for t in tries):
        return False
    # the mmap threshold is set, and glibc's own adjustment is off already either way
    _applied = True
    return mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1


def is_tuned() -> bool:
    """Whether :func:`keep_freed_memory` has set glibc's thresholds in this process (or the
    process it was forked from)."""
    return _applied
