"""Every bench script still runs end to end on the current code and prints what it says.

These are not timed tests (the figures are not compared with anything but zero): they
catch a bench that an API change broke, as the DDP rank of ``speed_model.py`` once was,
and a README speed row that names a figure the bench no longer prints. Slow: the quick
speed bench alone takes a few minutes on two cores.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"


def _run(script: str, *args: str, timeout: int = 900) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run([sys.executable, str(BENCH / script), *args], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{script} {' '.join(args)} failed:\n{p.stderr[-3000:]}"
    return p.stdout


def _readme_figures() -> list[str]:
    """The figure names in the first column of the README's speed table (``<source>`` kept
    as a placeholder; a name given as a suffix, ``/ `_workers```, joined to its stem)."""
    text = (ROOT / "README.md").read_text()
    table = text.split("### Speed", 1)[1].split("\n\n| figure |", 1)[1].split("\n\n", 1)[0]
    names = []
    for row in table.splitlines()[2:]:
        first = row.split("|")[1]
        ticks = re.findall(r"`([a-z0-9_<>]+)`", first)
        stem = None
        for t in ticks:
            if not t.startswith("_") and ("_per_" in t or t.endswith("_mb")):
                stem = t
                names.append(t)
            elif t.startswith("_") and stem is not None:
                base = re.sub(r"_(1thread|workers|1_worker|rank32)$", "", stem)
                names.append(base + t)
    return names


@pytest.mark.slow
def test_speed_bench_quick_prints_every_figure_the_readme_names():
    figures = json.loads(_run("speed.py", "--quick", "--json"))
    bad = {k: v for k, v in figures.items()
           if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0}
    assert not bad, f"figures that are not positive finite numbers: {bad}"
    names = _readme_figures()
    assert len(names) >= 20, names  # the parser found the table
    real = (ROOT.parent / "shared" / "data" / "real").is_dir()
    missing = []
    for n in names:
        if "<source>" in n:
            pat = re.compile("^" + re.escape(n).replace(re.escape("<source>"), "[a-z0-9]+") + "$")
            if real and not any(pat.match(k) for k in figures):
                missing.append(n)
        elif n not in figures:
            missing.append(n)
    assert not missing, f"README speed rows name figures the bench does not print: {missing}"


@pytest.mark.slow
def test_train_breakdown_runs_forward_and_backward_tables():
    out = json.loads(_run("train_breakdown.py", "--batches", "2", "--steps", "1", "--json"))
    assert set(out) == {"2"}, out
    assert out["2"]["agents"] > 0 and out["2"]["agents_per_s"] > 0
    text = _run("train_breakdown.py", "--batches", "2", "--steps", "1", "--backward",
                "--trainer-defaults")
    assert "| total |" in text


@pytest.mark.slow
def test_share_size_quick_times_both_modes():
    for args in (("--quick", "--json"), ("--quick", "--json", "--dataset")):
        rows = json.loads(_run("share_size.py", *args))
        assert rows and all(r["ratio"] > 0 for r in rows), rows


@pytest.mark.slow
def test_recall_ceiling_scores_an_oracle():
    out = json.loads(_run("recall_ceiling.py", "--scenes", "40", "--draws", "6", "--json"))
    for key in ("single", "best_of_6", "any_word"):
        assert 0 < out[key] <= 1, out


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc settings")
def test_malloc_ab_runs_both_settings():
    res = json.loads(_run("malloc_ab.py", "--quick", "--rounds", "1", "--json"))
    assert set(res) == {"default", "nlcap"} and all(len(v) == 1 for v in res.values())
    for rounds in res.values():
        assert {"sumo", "sumo_nomap", "sumo_2_workers", "peak_mib"} <= set(rounds[0])
        assert all(v > 0 for v in rounds[0].values())
