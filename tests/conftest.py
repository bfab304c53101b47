"""Shared fixtures. Real-data tests read ../shared/data/real and skip when it is absent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

# One torch thread: on a shared 2-core machine, OpenMP threads spinning against each other
# make small models many times slower (measured in bench/speed_model.py).
torch.set_num_threads(1)

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def real_data(sub: str = "") -> Path:
    """Path under ../shared/data/real, or skip the test with the reason."""
    p = REAL / sub
    if not p.exists():
        pytest.skip(f"real data sample {p} is not present (it sits beside the project, "
                    "../shared/data/real; CI has it)")
    return p


def load_bench(script: str):
    """The module of ``bench/<script>.py`` (the bench scripts are not a package), imported
    once as ``bench_<script>``."""
    import importlib.util
    import sys

    name = f"bench_{script}"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, Path(__file__).resolve().parents[1] / "bench" / f"{script}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return sys.modules[name]


def make_scene(seed: int = 0, n_agents: int = 3, n_past: int = 20, n_future: int = 30,
               lanes: bool = True, scenario_id: str | None = None):
    """A small random-walk scene for tests (not physically meaningful)."""
    from nlcap.scene import Lane, Scene, heading_from_positions, velocity_from_positions

    rng = np.random.default_rng(seed)
    t = n_past + n_future
    steps = rng.normal(0.5, 0.2, size=(n_agents, t, 2))
    pos = (np.cumsum(steps, axis=1) + rng.normal(0, 10, size=(n_agents, 1, 2))).astype(np.float32)
    valid = np.ones((n_agents, t), bool)
    if n_agents > 2:
        valid[2, :5] = False
    ln = (Lane("l0", np.array([[-50.0, 0.0], [50.0, 0.0]]), successors=("l1",),
               left_neighbor="l2"),
          Lane("l1", np.array([[50.0, 0.0], [60.0, 10.0], [60.0, 30.0]]), is_intersection=True,
               turn_direction="left", predecessors=("l0",))) if lanes else ()
    return Scene(
        scenario_id=scenario_id or f"test-{seed}", source="test", dt=0.1, n_past=n_past,
        track_ids=tuple(f"a{i}" for i in range(n_agents)),
        agent_types=("vehicle",) * n_agents, positions=pos,
        heading=heading_from_positions(pos, valid, n_past),
        velocity=velocity_from_positions(pos, valid, 0.1, n_past), valid=valid, focal=0,
        lanes=ln, meta={"note": "test", "seed": seed})


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory):
    """A small SUMO dataset simulated once per test session (about 2 s)."""
    from nlcap.sources.sumo import SimConfig, simulate_dataset

    out = tmp_path_factory.mktemp("sim") / "ds"
    simulate_dataset(SimConfig(scenes=60, seed=3, windows_per_chunk=30, sim_seconds=90), out)
    return out
