"""nlcap.alloc: glibc's malloc thresholds, set by the nlcap command (each check runs in a
fresh interpreter: the setting is process-wide and cannot be undone)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

glibc = pytest.mark.skipif(not sys.platform.startswith("linux")
                           or platform.libc_ver()[0] != "glibc",
                           reason="glibc's mallopt is what nlcap.alloc sets")

# a 64 MiB array written, freed and made again, 4 times: the page faults of the last 3
FAULTS = r"""
import resource, sys
import numpy as np
if sys.argv[1] == "tune":
    from nlcap.alloc import keep_freed_memory
    assert keep_freed_memory()
a = np.ones(8 << 20); del a
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    a = np.ones(8 << 20); del a
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""


def _py(code: str, *args: str, **env: str) -> str:
    e = dict(os.environ, **env)
    if "NLCAP_MALLOC" not in env:
        e.pop("NLCAP_MALLOC", None)
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                       env=e)
    assert p.returncode == 0, p.stderr
    return p.stdout.strip().splitlines()[-1]


@glibc
def test_freed_arrays_are_reused_without_page_faults():
    # glibc's own setting maps each 64 MiB array afresh: at least one fault per 2 MiB
    # (transparent huge pages) or per 4 KiB page, every time; nlcap's reuses the freed block
    assert int(_py(FAULTS, "plain")) >= 3 * (64 << 20) // (2 << 20)
    assert int(_py(FAULTS, "tune")) <= 8


@glibc
def test_the_nlcap_command_sets_it_unless_told_not_to():
    code = "from nlcap import alloc, cli; cli.main([]); print(alloc.is_tuned())"
    assert _py(code) == "True"
    assert _py(code, NLCAP_MALLOC="default") == "False"
    assert _py("from nlcap import alloc; print(alloc.keep_freed_memory(), alloc.is_tuned())",
               NLCAP_MALLOC="default") == "False False"


def test_elsewhere_it_reports_that_nothing_was_set(monkeypatch):
    from nlcap import alloc

    monkeypatch.setattr(alloc.sys, "platform", "darwin")
    assert alloc.keep_freed_memory() is False
