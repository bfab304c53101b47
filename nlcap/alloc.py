"""The C allocator's settings for nlcap's array-heavy passes (glibc only).

The labeller allocates and frees arrays of hundreds of kilobytes to hundreds of megabytes
in every chunk. glibc serves blocks above ``M_MMAP_THRESHOLD`` (128 KiB at first, raised
on its own as large blocks are freed) with a fresh ``mmap`` and returns them on ``free``,
and gives back the top of the heap beyond ``M_TRIM_THRESHOLD``: each new array then costs
the kernel a page fault and a zeroed page for every 4 KiB it touches (40,000-55,000 faults
per labelling of 700 Argoverse 1 sequences). With both thresholds raised, freed blocks stay
in the heap and the next chunk reuses them. ``python bench/malloc_ab.py`` measures the
effect side by side; README.md (Speed) has the figures.

The price is that memory freed by a pass stays with the process (its resident size stays
near its peak, which the pass reached anyway) until the process ends. The setting is
process-wide, so the library never makes it on its own: the ``nlcap`` command calls
:func:`keep_freed_memory` at start (``NLCAP_MALLOC=default`` turns that off), and a program
that calls the library can call it too.
"""

from __future__ import annotations

import ctypes
import os
import sys

#: blocks at least this large still get their own mmap (and go back to the system on free)
MMAP_THRESHOLD = 256 << 20
#: free memory at the top of the heap beyond this is given back to the system
TRIM_THRESHOLD = 1 << 30

_M_TRIM_THRESHOLD = -1  # glibc's malloc.h
_M_MMAP_THRESHOLD = -3

_applied = False


def keep_freed_memory(mmap_threshold: int = MMAP_THRESHOLD,
                      trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Raise glibc's mmap and trim thresholds for this process (and the processes it forks
    later). True where they are set; False where the C library is not glibc (macOS,
    Windows, musl), where ``mallopt`` refuses a value, or where the environment variable
    ``NLCAP_MALLOC`` is ``default``. Calling it again is harmless."""
    global _applied
    if os.environ.get("NLCAP_MALLOC", "").strip().lower() == "default":
        return False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
        gnu = libc.gnu_get_libc_version  # only glibc has it (musl's mallopt does nothing)
    except (OSError, AttributeError):
        return False
    gnu.restype = ctypes.c_char_p
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    ok = mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1 and ok
    _applied = _applied or ok
    return ok


def is_tuned() -> bool:
    """Whether :func:`keep_freed_memory` has set the thresholds in this process."""
    return _applied
