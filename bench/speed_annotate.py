"""Speed of the synthetic-language labeller (run by bench/speed.py, or alone).

    python bench/speed_annotate.py [--quick]

Simulates SUMO scenes once (not timed), then times :func:`nlcap.annotation.synthetic.describe`
on the in-memory scenes (best of a few runs; the scene list is repeated to make each timed
run long enough). Figures, in trajectories (agents) per second:

``annotate_trajectories_per_s``         with lanes (every filter), ``workers`` processes (wall)
``annotate_trajectories_per_s_1core``   the same in one process (wall clock)
``annotate_trajectories_per_cpu_s``     the same per second of this process's CPU time (stable
                                        on a busy shared machine, where wall clock is not)
``annotate_workers_trajectories_per_cpu_s``  ``workers`` processes, per second of their CPU time
                                        together (this process and its forked workers): below
                                        the 1-process figure by what forking costs (page
                                        faults, smaller chunks in the workers, the pool)
``annotate_nomap_trajectories_per_s``   the same scenes without lanes (no lane tokens), 1 core
``annotate_nomap_trajectories_per_cpu_s``  the same per CPU second
``annotate_nomap_trajectories_per_s_workers``  the same without lanes, ``workers`` processes
                                        (wall): the goal's own setting, 2 cores
``annotate_load_scenes_per_s``          reading scenes back from the Arrow dataset (for
                                        scale: most of ``nlcap annotate``'s time)
``annotate_dataset_trajectories_per_s``  what ``nlcap annotate`` does: read the scenes from
                                        the Arrow dataset and label them, one process
``annotate_dataset_trajectories_per_s_workers``  the same with ``workers`` forked processes
                                        that each read and label batches of rows (they fork
                                        only where each gets ``_DS_SHARE_AGENTS``
                                        trajectories: with --quick's 300 scenes, one process)
``annotate_real_<source>_trajectories_per_s``  (where ``../shared/data/real`` is present) the
                                        same labelling on real scenes with their maps: the
                                        samples of Argoverse 2 (1 scenario, 58 tracks, 71
                                        lanes), WOMD (1, 83 tracks, 198 lanes) and ScenarioNet
                                        (4 nuScenes scenes, 376 tracks, 320-460 lanes), each
                                        repeated to at least 160 scenes; one process /
                                        ``_workers``. Few real scenes, repeated: read them as
                                        the cost of these map and scene sizes, not as a
                                        dataset's figure. Also the paper's own dataset,
                                        Argoverse 1 (5 s sequences of 50 steps): the 14 of
                                        its 20 sample sequences that step 0.1 s (the reader
                                        refuses the other 6), 404 tracks, repeated to 700
                                        sequences (20,200 tracks); the sample has no maps,
                                        so no lane tokens
``annotate_real_<source>_peak_mb``      (where the samples are present) the peak resident
                                        memory, in MiB, that labelling one chunk of 512 such
                                        scenes (the sample repeated) adds, in a fresh process
``annotate_load_avg_1min``              the machine's 1-minute load average when the timing
                                        ended (on a shared machine: how far to trust wall clock)
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path



def _best(fn, repeats: int, clock=time.perf_counter) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = clock()
        fn()
        best = min(best, clock() - t)
    return best


def _cpu_all() -> float:
    """CPU seconds of this process and of its children that have ended (the forked workers:
    the pool joins them before ``describe`` returns)."""
    import resource  # POSIX only (the forked workers are too)

    a = resource.getrusage(resource.RUSAGE_SELF)
    b = resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def _real_scenes(source: str, root: Path) -> list:
    """The sample's scenes, as the reader's defaults give them. Argoverse 1's sample has 6
    sequences that the reader refuses (their steps are not 0.1 s): they are left out here,
    and the count is checked so that a change to the reader shows."""
    from nlcap.sources import get_reader

    if source != "argoverse1":
        return list(get_reader(source).scenes(root / source))
    results = list(get_reader(source).results(root / source))
    bad = [r.item for r in results if r.skipped]
    if len(bad) != 6:
        raise RuntimeError(f"expected the reader to refuse 6 Argoverse 1 sample sequences, "
                           f"it refused {len(bad)}: {bad}")
    return [s for r in results for s in r.scenes]


def real_figures(quick: bool, workers: int) -> dict[str, float]:
    """Labelling speed on the real samples, with their maps where they have them (none
    where the folder is absent)."""
    from nlcap.annotation import synthetic as syn

    out: dict[str, float] = {}
    if not REAL.is_dir():
        return out
    cfg = syn.SyntheticConfig()
    for source in ("argoverse1", "argoverse2", "womd", "scenarionet"):
        if not (REAL / source).is_dir():
            continue
        scenes = _real_scenes(source, REAL)
        # at least 160 scenes; Argoverse 1's small map-less scenes at least 20,000 tracks,
        # so that a timed run is long enough to fork for
        k = -(-160 // len(scenes))
        if source == "argoverse1":
            k = max(k, -(-20_000 // sum(s.n_agents for s in scenes)))
        batch = scenes * k
        agents = sum(s.n_agents for s in batch)
        syn.describe(scenes, cfg)  # warm up
        reps = 2 if quick else 3
        t1 = _best(lambda: syn.describe(batch, cfg), reps)
        tw = _best(lambda: syn.describe(batch, cfg, workers=workers), reps) \
            if workers > 1 else t1
        out[f"annotate_real_{source}_trajectories_per_s"] = round(agents / t1, 1)
        out[f"annotate_real_{source}_trajectories_per_s_workers"] = round(agents / tw, 1)
        out[f"annotate_real_{source}_peak_mb"] = chunk_peak_mb(source)
    return out


#: run in a fresh interpreter: the peak resident memory (KiB) that describe() of one chunk
#: of 512 real scenes adds to what the process held before. Linux: the peak (VmHWM) reset
#: just before (clear_refs 5); getrusage's ru_maxrss would carry the forking process's
#: peak over exec
_PEAK = """
import sys
sys.path.insert(0, sys.argv[3])  # the nlcap that the bench runs
from pathlib import Path
from nlcap.annotation import synthetic as syn
if sys.argv[5] == "1":  # the parent's malloc thresholds (nlcap.alloc), which exec resets
    from nlcap.alloc import keep_freed_memory
    keep_freed_memory()
sys.path.insert(0, sys.argv[4])  # this bench's folder
from speed_annotate import _real_scenes
scenes = _real_scenes(sys.argv[1], Path(sys.argv[2]))
chunk = (scenes * -(-512 // len(scenes)))[:512]
def status(key):
    with open("/proc/self/status") as f:
        return int(next(x for x in f if x.startswith(key + ":")).split()[1])
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")
before = status("VmRSS")
syn.describe(chunk)
print(status("VmHWM") - before)
"""


def chunk_peak_mb(source: str) -> float:
    """Peak memory (MiB) added by labelling a 512-scene chunk of ``source``'s sample (Linux:
    -1 where ``/proc/self/clear_refs`` is not there)."""
    import subprocess

    if not Path("/proc/self/clear_refs").exists():
        return -1.0

    import nlcap

    here = str(Path(nlcap.__file__).resolve().parents[1])
    from nlcap.alloc import is_tuned

    r = subprocess.run([sys.executable, "-c", _PEAK, source, str(REAL), here,
                        str(Path(__file__).resolve().parent), "1" if is_tuned() else "0"],
                       capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(f"the peak-memory child for {source} failed:\n{r.stderr[-2000:]}")
    return round(int(r.stdout.split()[-1]) / 1024, 1)


def run(quick: bool) -> dict[str, float]:
    from nlcap.annotation import synthetic as syn
    from nlcap.data import load_scenes, write_scenes
    from nlcap.sources.sumo import SimConfig, simulate

    n = 300 if quick else 1500
    scenes = list(simulate(SimConfig(scenes=n, seed=11, workers=2)))
    reps = 4 if quick else 8
    batch = scenes * reps
    agents = sum(s.n_agents for s in batch)
    cfg = syn.SyntheticConfig()
    workers = min(2, os.cpu_count() or 1)
    syn.describe(scenes[:50], cfg)  # warm up
    t1 = _best(lambda: syn.describe(batch, cfg), 3)
    tw = _best(lambda: syn.describe(batch, cfg, workers=workers), 3) if workers > 1 else t1
    nomap = [s.replace(lanes=()) for s in batch]
    tn = _best(lambda: syn.describe(nomap, cfg), 3)
    tnw = _best(lambda: syn.describe(nomap, cfg, workers=workers), 3) if workers > 1 else tn
    c1 = _best(lambda: syn.describe(batch, cfg), 3, time.process_time)
    cw = _best(lambda: syn.describe(batch, cfg, workers=workers), 3, _cpu_all) \
        if workers > 1 else c1
    cn = _best(lambda: syn.describe(nomap, cfg), 3, time.process_time)
    with tempfile.TemporaryDirectory() as d:
        write_scenes(scenes, Path(d) / "ds")
        ds = load_scenes(Path(d) / "ds")
        tl = _best(lambda: list(ds), 2)
        tdn = sum(s.n_agents for s in scenes)
        td1 = _best(lambda: syn.annotate_dataset(ds, cfg, batch=512), 2)
        tdw = _best(lambda: syn.annotate_dataset(ds, cfg, workers=workers, batch=512), 2)
    real = real_figures(quick, workers)
    return {
        **real,
        "annotate_trajectories_per_s": round(agents / tw, 1),
        "annotate_trajectories_per_s_1core": round(agents / t1, 1),
        "annotate_trajectories_per_cpu_s": round(agents / c1, 1),
        "annotate_workers_trajectories_per_cpu_s": round(agents / cw, 1),
        "annotate_nomap_trajectories_per_s": round(agents / tn, 1),
        "annotate_nomap_trajectories_per_cpu_s": round(agents / cn, 1),
        "annotate_nomap_trajectories_per_s_workers": round(agents / tnw, 1),
        "annotate_load_scenes_per_s": round(len(scenes) / tl, 1),
        "annotate_dataset_trajectories_per_s": round(tdn / td1, 1),
        "annotate_dataset_trajectories_per_s_workers": round(tdn / tdw, 1),
        "annotate_workers": float(workers),
        "annotate_load_avg_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg")
        else -1.0,
    }


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=1))
