"""Shared fixtures. Real-data tests read ../shared/data/real and skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

# One torch thread: on a shared 2-core machine, OpenMP threads spinning against each other
# make small models many times slower (measured in bench/speed_model.py).
torch.set_num_threads(1)

# Tests that call nlcap.cli.main in process would otherwise set glibc's malloc thresholds
# (nlcap.alloc) for the rest of the session, from whichever test runs first; the tests of
# that setting run their checks in fresh interpreters, with this variable removed.
os.environ.setdefault("NLCAP_MALLOC", "default")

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


def assert_same_scenes(got, want) -> None:
    """Two lists of Scenes are the same field by field, with the same types, dtypes and
    shapes, arrays read-only (the column-wise dataset decoder against the row-wise one)."""
    import dataclasses

    assert len(got) == len(want)
    for a, b in zip(got, want):
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if f.name == "lanes":
                assert type(x) is tuple and len(x) == len(y), (a.scenario_id, "lanes")
                for la, lb in zip(x, y):
                    assert la == lb, (a.scenario_id, la.id, lb.id)
                    for g in dataclasses.fields(la):
                        u, v = getattr(la, g.name), getattr(lb, g.name)
                        assert type(u) is type(v), (a.scenario_id, la.id, g.name)
                        if isinstance(u, tuple):
                            assert all(type(e) is str for e in u)
                    assert la.centerline.dtype == np.float32 and la.centerline.shape == \
                        lb.centerline.shape and not la.centerline.flags.writeable
            elif isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and x.shape == y.shape, (a.scenario_id, f.name)
                assert np.array_equal(x, y) and not x.flags.writeable, (a.scenario_id, f.name)
            else:
                assert type(x) is type(y) and x == y, (a.scenario_id, f.name, x, y)


def assert_collated_lanes_as_per_scene(scenes, cfg) -> None:
    """:func:`nlcap.data.collate` (every scene's lanes resampled together, grouped by point
    count) gives, bit for bit, the lanes of :func:`nlcap.data.scene_arrays` of each scene."""
    from nlcap.data import collate, scene_arrays

    got = collate(scenes, cfg).lanes.numpy()
    want = np.stack([scene_arrays(s, cfg)["lanes"] for s in scenes])
    assert got.dtype == want.dtype and np.array_equal(got, want)


def assert_lane_arrays_as_plain(scene, cfg) -> None:
    """:func:`nlcap.data.scene_arrays`' lane arrays equal, bit for bit, those of the plain
    per-lane loop it replaced (each lane into the frame, its nearest point, one
    :func:`resample_polyline` per kept lane)."""
    from nlcap.data import resample_polyline, scene_arrays
    from nlcap.scene import to_frame

    origin, yaw = scene.frame()
    lanes = np.zeros((cfg.max_lanes, cfg.lane_points, 2), np.float32)
    lmask = np.zeros(cfg.max_lanes, bool)
    lattr = np.zeros((cfg.max_lanes, 4), np.float32)
    if scene.lanes:
        local = [to_frame(ln.centerline, origin, yaw) for ln in scene.lanes]
        dist = np.array([np.min(np.linalg.norm(c, axis=-1)) for c in local])
        order = [k for k in np.argsort(dist, kind="stable") if dist[k] <= cfg.lane_radius]
        for j, k in enumerate(order[: cfg.max_lanes]):
            ln = scene.lanes[k]
            lanes[j] = resample_polyline(local[k], cfg.lane_points)
            lmask[j] = True
            lattr[j] = (ln.is_intersection, ln.turn_direction == "left",
                        ln.turn_direction == "right", ln.turn_direction == "straight")
    got = scene_arrays(scene, cfg)
    for name, want in (("lanes", lanes), ("lane_mask", lmask), ("lane_attr", lattr)):
        assert got[name].dtype == want.dtype and np.array_equal(got[name], want), \
            (scene.scenario_id, name)
