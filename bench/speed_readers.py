"""Reader speed on the real samples in ../shared/data/real (replicated to a useful size).

Figures (per second, wall clock, including worker start-up):

* ``<source>_<items>_per_s``: reading and building scenes with ``--workers 2`` (no writing);
  ``..._1worker`` the same in one process;
* ``<source>_convert_<items>_per_s``: the whole ``convert`` (reading + writing the Arrow
  dataset), 2 workers;
* ``<source>_<items>_per_cpu_s``: items per CPU second of the one-process run (what one
  core gives when the machine is shared and wall-clock figures are noisy);
* ``crc32c_mib_per_s``: the CRC32C used for TFRecord checks.

Goals on 2 cores (issue 3): argoverse1_sequences_per_s >= 500, womd_scenarios_per_s >= 20.
Sources whose samples are absent are left out (a note goes to stderr). Data: Argoverse 1.1 /
Argoverse 2 (CC BY-NC-SA 4.0), Waymo Open Motion Dataset (Waymo Dataset License),
ScenarioNet nuScenes-mini (CC BY-NC-SA 4.0), ETH/UCY.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

REAL = HERE.parent.parent / "shared" / "data" / "real"


def _read_rate(reader, path: Path, workers: int, options=None) -> tuple[float, int]:
    from nlcap.sources.common import Window, _iter_results

    options = options or {}
    t = time.perf_counter()
    c = time.process_time()
    units = reader.units(path, options)
    n = scenes = 0
    for r in _iter_results(reader, units, Window(), options, workers):
        n += 1
        scenes += len(r.scenes)
        if r.skipped:
            raise RuntimeError(f"benchmark input skipped: {r.error}")
    _LAST_CPU[0] = n / max(time.process_time() - c, 1e-9)  # meaningful for workers=1
    return n / (time.perf_counter() - t), scenes


_LAST_CPU = [0.0]


def _convert_rate(reader, path: Path, out: Path, workers: int, options=None) -> float:
    from nlcap.sources.common import convert

    t = time.perf_counter()
    rep = convert(reader, path, out, workers=workers, overwrite=True, options=options)
    return rep.read / (time.perf_counter() - t)


def _links(src_files: list[Path], dst: Path, copies: int) -> None:
    dst.mkdir(parents=True, exist_ok=True)
    for c in range(copies):
        for f in src_files:
            os.symlink(f, dst / f"{c:04d}_{f.name}")


def run(quick: bool) -> dict[str, float]:
    from nlcap.sources import get_reader
    from nlcap.sources.womd import crc32c_numpy, frame_record

    figures: dict[str, float] = {}
    tmp = Path(tempfile.mkdtemp(prefix="nlcap-bench-readers-"))
    try:
        data = os.urandom(8 << 20)
        t = time.perf_counter()
        crc32c_numpy(data)
        figures["crc32c_mib_per_s"] = 8 / (time.perf_counter() - t)

        av1 = REAL / "argoverse1"
        if av1.is_dir():
            d = tmp / "av1"
            _links(sorted(av1.glob("*.csv")), d, 50 if quick else 250)  # 1000 / 5000 sequences
            r = get_reader("argoverse1")
            # every sample sequence, those off 10 Hz too (the reader refuses 6 of the 20 by
            # default, after reading them whole)
            keep = {"step_tolerance": float("inf")}
            figures["argoverse1_sequences_per_s"], _ = _read_rate(r, d, 2, keep)
            figures["argoverse1_sequences_per_s_1worker"], _ = _read_rate(r, d, 1, keep)
            figures["argoverse1_sequences_per_cpu_s"] = _LAST_CPU[0]
            figures["argoverse1_convert_sequences_per_s"] = _convert_rate(r, d, tmp / "o1", 2,
                                                                          keep)
        else:
            print(f"speed_readers: {av1} absent, no argoverse1 figures", file=sys.stderr)

        womd = REAL / "womd" / "motion_data_one_scenario.tfrecord"
        if womd.is_file():
            d = tmp / "womd"
            d.mkdir()
            rec = womd.read_bytes()
            per_file = 10 if quick else 40
            # copies of the one scenario, each with a scenario id of its own (same length, so
            # only the payload's CRC changes): convert refuses an id met twice
            payload = rec[12:-4]
            sid = b"637f20cafde22ff8"
            if payload.count(sid) != 1:
                raise RuntimeError(f"{womd}: expected its scenario id once in the record")
            for k in range(4):
                (d / f"part{k}.tfrecord").write_bytes(b"".join(
                    frame_record(payload.replace(sid, f"{k * per_file + j:016x}".encode()))
                    for j in range(per_file)))
            r = get_reader("womd")
            figures["womd_scenarios_per_s"], _ = _read_rate(r, d, 2)
            figures["womd_scenarios_per_s_1worker"], _ = _read_rate(r, d, 1)
            figures["womd_scenarios_per_cpu_s"] = _LAST_CPU[0]
            figures["womd_convert_scenarios_per_s"] = _convert_rate(r, d, tmp / "o2", 2)
        else:
            print(f"speed_readers: {womd} absent, no womd figures", file=sys.stderr)

        av2 = REAL / "argoverse2"
        if av2.is_dir():
            d = tmp / "av2"
            for c in range(20 if quick else 100):
                sub = d / f"{c:04d}"
                sub.mkdir(parents=True)
                for f in av2.iterdir():
                    os.symlink(f, sub / f.name)
            r = get_reader("argoverse2")
            figures["argoverse2_scenarios_per_s"], _ = _read_rate(r, d, 2)

        sn = REAL / "scenarionet"
        if sn.is_dir():
            d = tmp / "sn"
            files = [f for f in sorted(sn.rglob("sd_*.pkl"))]
            _links(files, d, 3 if quick else 10)
            r = get_reader("scenarionet")
            figures["scenarionet_scenarios_per_s"], _ = _read_rate(r, d, 2)

        eth = REAL / "eth_ucy" / "eth"
        if eth.is_dir():
            r = get_reader("eth_ucy")
            t = time.perf_counter()
            _, scenes = _read_rate(r, eth, 2)
            figures["eth_ucy_windows_per_s"] = scenes / (time.perf_counter() - t)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return figures


if __name__ == "__main__":
    for k, v in sorted(run("--quick" in sys.argv).items()):
        print(f"{k:40s} {v:12,.1f}")
