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
import platform
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"


def _run(script: str, *args: str, timeout: int = 900, stderr: bool = False):
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    env.pop("NLCAP_MALLOC", None)  # the benches as a user runs them (conftest sets it)
    p = subprocess.run([sys.executable, str(BENCH / script), *args], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{script} {' '.join(args)} failed:\n{p.stderr[-3000:]}"
    return (p.stdout, p.stderr) if stderr else p.stdout


def _readme_figures() -> list[str]:
    """The figure names in the first column of the README's speed table (placeholders such
    as ``<source>`` kept; a name given as a suffix, ``/ `_workers```, joined to its stem)."""
    text = (ROOT / "README.md").read_text()
    table = text.split("### Speed", 1)[1].split("\n\n| figure |", 1)[1].split("\n\n", 1)[0]
    names = []
    for row in table.splitlines()[2:]:
        first = row.split("|")[1]
        ticks = re.findall(r"`([a-z0-9_<>]+)`", first)
        stem = None
        found = 0
        for t in ticks:
            if not t.startswith("_") and ("_per_" in t or "_mb" in t or t.endswith("_s")):
                stem = t
                names.append(t)
                found += 1
            elif t.startswith("_") and stem is not None:
                names.append(re.sub(r"_(1thread|workers|rank32)$", "", stem) + t)
                found += 1
        assert found, f"a README speed row names no figure: {first.strip()[:80]}"
    return names


REAL_SOURCES = ("argoverse2", "womd", "scenarionet")  # the samples with maps


@pytest.mark.slow
def test_speed_bench_quick_prints_every_figure_the_readme_names():
    out, err = _run("speed.py", "--quick", "--json", stderr=True)
    figures = json.loads(out)
    bad = {k: v for k, v in figures.items()
           if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0}
    assert not bad, f"figures that are not positive finite numbers: {bad}"
    if sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc":
        assert "[malloc thresholds: nlcap.alloc]" in err
    names = _readme_figures()
    assert len(names) >= 30, names  # the parser found the table
    real = ROOT.parent / "shared" / "data" / "real"
    missing = []
    for n in names:
        if n.startswith("annotate_real_"):  # only where the samples sit beside the project
            sources = [s for s in REAL_SOURCES if (real / s).is_dir()] if "<source>" in n \
                else [n.split("_")[2]]
            want = [n.replace("<source>", s) for s in sources if (real / s).is_dir()]
        elif "<" in n:
            pat = re.compile("^" + re.sub(r"<[a-z]+>", "[a-z0-9]+", n) + "$")
            want = [] if any(pat.match(k) for k in figures) else [n]
        else:
            want = [n]
        missing += [w for w in want if w not in figures]
    assert not missing, f"README speed rows name figures the bench does not print: {missing}"


@pytest.mark.slow
def test_speed_bench_can_leave_the_c_library_s_malloc_settings():
    _, err = _run("speed.py", "--quick", "--json", "--only", "vocab", "--malloc", "default",
                  stderr=True)
    assert "[malloc thresholds: the C library default]" in err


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
@pytest.mark.skipif(not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
                    reason="glibc's malloc settings")
def test_malloc_ab_runs_both_settings():
    # the bench checks that each child ran with its setting (nlcap.alloc.is_tuned)
    res = json.loads(_run("malloc_ab.py", "--quick", "--rounds", "1", "--json"))
    assert set(res) == {"default", "nlcap"} and all(len(v) == 1 for v in res.values())
    for rounds in res.values():
        assert {"sumo", "sumo_nomap", "sumo_2_workers", "peak_mib"} <= set(rounds[0])
        assert all(v > 0 for v in rounds[0].values())
