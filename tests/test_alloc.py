"""nlcap.alloc: glibc's malloc thresholds, set by the nlcap command (each check of the real
setting runs in a fresh interpreter: it is process-wide and cannot be undone)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

glibc = pytest.mark.skipif(not sys.platform.startswith("linux")
                           or platform.libc_ver()[0] != "glibc",
                           reason="glibc's mallopt is what nlcap.alloc sets")

# three 20 MiB arrays written and freed, 4 times: the page faults of the last 3 rounds.
# glibc's own setting maps the first afresh, raises its mmap threshold to 20 MiB and its
# trim threshold to 40 MiB, so the 60 MiB freed at the heap's top is given back each round
FAULTS = r"""
import ctypes, resource, sys
import numpy as np
if sys.argv[1] == "tune":
    from nlcap.alloc import keep_freed_memory
    assert keep_freed_memory()
elif sys.argv[1] == "trim-only":  # what an old glibc would be left with by a careless tuner
    assert ctypes.CDLL("libc.so.6").mallopt(-1, 1 << 30) == 1
def rnd():
    a = [np.ones(20 << 17) for _ in range(3)]
    del a
rnd()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    rnd()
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
    # at least one fault per 2 MiB (transparent huge pages) or per 4 KiB page, each round
    least = 3 * (60 << 20) // (2 << 20)
    assert int(_py(FAULTS, "plain")) >= least
    assert int(_py(FAULTS, "trim-only")) >= least  # the trim threshold alone does not do it
    assert int(_py(FAULTS, "tune")) <= 8


@glibc
def test_the_nlcap_command_and_the_trainer_set_it_unless_told_not_to():
    code = "from nlcap import alloc, cli; cli.main([]); print(alloc.is_tuned())"
    assert _py(code) == "True"
    assert _py(code, NLCAP_MALLOC="default") == "False"
    train = ("from nlcap import alloc, train\ntry:\n    train.main(['--help'])\n"
             "except SystemExit:\n    pass\nprint(alloc.is_tuned())")
    assert _py(train) == "True"
    assert _py("from nlcap import alloc; print(alloc.keep_freed_memory(), alloc.is_tuned())",
               NLCAP_MALLOC="default") == "False False"


class _FakeLib:
    def __init__(self, mallopt_result: int | None, glibc: bool = True):
        self.calls: list[tuple[int, int]] = []
        if glibc:
            self.gnu_get_libc_version = object()
        if mallopt_result is not None:
            def mallopt(param, value):
                self.calls.append((param, value))
                return mallopt_result
            self.mallopt = mallopt


@pytest.mark.parametrize("case", ["no libc", "not glibc", "no mallopt", "refused"])
def test_nothing_is_set_where_glibc_or_its_consent_is_missing(monkeypatch, case):
    import ctypes

    from nlcap import alloc

    monkeypatch.setattr(alloc.sys, "platform", "linux")
    monkeypatch.delenv("NLCAP_MALLOC", raising=False)
    monkeypatch.setattr(alloc, "_applied", False)
    lib = {"not glibc": _FakeLib(1, glibc=False), "no mallopt": _FakeLib(None),
           "refused": _FakeLib(0)}.get(case)

    def cdll(name):
        if lib is None:
            raise OSError(f"{name}: cannot open shared object file")
        return lib

    monkeypatch.setattr(ctypes, "CDLL", cdll)
    assert alloc.keep_freed_memory() is False
    assert alloc.is_tuned() is False
    if case == "refused":  # the trim threshold is left alone when the mmap one is refused
        assert lib.calls == [(alloc._M_MMAP_THRESHOLD, 256 << 20),
                             (alloc._M_MMAP_THRESHOLD, 32 << 20)]


def test_both_thresholds_are_set_when_glibc_accepts(monkeypatch):
    import ctypes

    from nlcap import alloc

    monkeypatch.setattr(alloc.sys, "platform", "linux")
    monkeypatch.delenv("NLCAP_MALLOC", raising=False)
    monkeypatch.setattr(alloc, "_applied", False)
    lib = _FakeLib(1)
    monkeypatch.setattr(ctypes, "CDLL", lambda name: lib)
    assert alloc.keep_freed_memory() is True and alloc.is_tuned() is True
    assert lib.calls == [(alloc._M_MMAP_THRESHOLD, 256 << 20), (alloc._M_TRIM_THRESHOLD, 1 << 30)]


def test_an_old_glibc_gets_its_largest_mmap_threshold(monkeypatch):
    """glibc before 2.35 refuses an mmap threshold above 32 MiB."""
    import ctypes

    from nlcap import alloc

    monkeypatch.setattr(alloc.sys, "platform", "linux")
    monkeypatch.delenv("NLCAP_MALLOC", raising=False)
    monkeypatch.setattr(alloc, "_applied", False)
    lib = _FakeLib(1)
    calls = lib.calls

    def mallopt(param, value):
        calls.append((param, value))
        return 0 if param == alloc._M_MMAP_THRESHOLD and value > 32 << 20 else 1

    lib.mallopt = mallopt
    monkeypatch.setattr(ctypes, "CDLL", lambda name: lib)
    assert alloc.keep_freed_memory() is True and alloc.is_tuned() is True
    assert calls == [(alloc._M_MMAP_THRESHOLD, 256 << 20), (alloc._M_MMAP_THRESHOLD, 32 << 20),
                     (alloc._M_TRIM_THRESHOLD, 1 << 30)]
    monkeypatch.setattr(alloc, "_applied", False)
    calls.clear()
    assert alloc.keep_freed_memory(64 << 20) is False and alloc.is_tuned() is False
    assert calls == [(alloc._M_MMAP_THRESHOLD, 64 << 20)]


def test_off_linux_or_out_of_range_values(monkeypatch):
    from nlcap import alloc

    monkeypatch.setattr(alloc, "_applied", False)
    monkeypatch.delenv("NLCAP_MALLOC", raising=False)
    with pytest.raises(ValueError, match="a C int"):
        alloc.keep_freed_memory(2**32)
    with pytest.raises(ValueError, match="trim_threshold"):
        alloc.keep_freed_memory(1 << 20, -1)
    monkeypatch.setattr(alloc.sys, "platform", "darwin")
    assert alloc.keep_freed_memory() is False and alloc.is_tuned() is False
