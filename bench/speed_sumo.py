"""Simulation throughput: scenes per second from `nlcap simulate` (SUMO + windowing + Arrow).

Also reports the peak RSS growth between a small and a large run, to show that memory is
bounded by one simulation chunk rather than by the number of scenes.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path


def _run(scenes: int, workers: int, out: Path) -> tuple[float, float]:
    # peak RSS from /proc/self/status VmHWM: getrusage's ru_maxrss survives exec and would
    # report the parent benchmark's peak instead
    from nlcap.alloc import is_tuned

    code = (
        # the parent's malloc thresholds (nlcap.alloc), which exec resets
        ("from nlcap.alloc import keep_freed_memory; keep_freed_memory()\n"
         if is_tuned() else "") +
        "import re, time\n"
        "from nlcap.sources.sumo import SimConfig, simulate_dataset\n"
        "t = time.perf_counter()\n"
        f"simulate_dataset(SimConfig(scenes={scenes}, seed=0, workers={workers}), r'{out}')\n"
        "dt = time.perf_counter() - t\n"
        "hwm = re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1)\n"
        "print(dt, int(hwm) / 1024)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    dt, rss = map(float, r.stdout.split())
    return dt, rss


def run(quick: bool) -> dict[str, float]:
    small, large = (200, 600) if quick else (500, 3000)
    with tempfile.TemporaryDirectory() as d:
        t1, rss_small = _run(small, 2, Path(d) / "a")
        t2, rss_large = _run(large, 2, Path(d) / "b")
        t3, _ = _run(small, 1, Path(d) / "c")
    return {
        "simulate_scenes_per_s": large / t2,
        "simulate_scenes_per_s_1_worker": small / t3,
        f"simulate_peak_rss_mb_{small}_scenes": rss_small,
        f"simulate_peak_rss_mb_{large}_scenes": rss_large,
    }
