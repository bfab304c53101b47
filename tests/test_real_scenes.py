"""Predictions on real driving scenes: a small model trained on the embedded default (SUMO)
samples sentences and world-frame trajectories for the converted WOMD, Argoverse 2 and
ScenarioNet samples, and plots them over their real lanes."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
SOURCES = {"womd": "womd", "argoverse2": "argoverse2", "scenarionet": "scenarionet"}


@pytest.fixture(scope="module")
def sumo_run(sim_dataset, tmp_path_factory):
    """A language model trained for one epoch on a copy of the session's SUMO scenes."""
    from nlcap.cli import main as nlcap
    from nlcap.train import TrainConfig, train

    root = tmp_path_factory.mktemp("real_scenes")
    data = root / "sumo"
    shutil.copytree(sim_dataset, data)  # annotate writes a column: not into the shared one
    assert nlcap(["annotate", str(data)]) == 0
    run = root / "run"
    train(TrainConfig(data=str(data), out=str(run), epochs=1, batch_size=16, seed=0,
                      progress=False))
    return run


@pytest.mark.parametrize("source", sorted(SOURCES))
def test_sample_on_real_scenes(source, sumo_run, tmp_path, capsys):
    src = REAL / SOURCES[source]
    if not src.exists():
        pytest.skip(f"real data sample {src} is not present (it sits beside the project, "
                    "../shared/data/real; CI has it)")
    from nlcap.cli import main as nlcap
    from nlcap.data import load_scenes

    data = tmp_path / source
    # the model was trained on 2 s + 3 s at 10 Hz: cut the real logs the same way
    assert nlcap(["convert", "--source", source, str(src), "--out", str(data), "--past", "20",
                  "--future", "30", "--json"]) == 0
    capsys.readouterr()
    ds = load_scenes(data)
    assert len(ds) >= 1 and ds.info()["dt"] == pytest.approx(0.1)
    # the column-wise decoder gives the row-wise scenes on real lanes too
    from conftest import assert_lane_arrays_as_plain, assert_same_scenes

    assert_same_scenes(ds.scenes(range(len(ds))), [ds[i] for i in range(len(ds))])
    from nlcap.data import BatchConfig

    for s in ds:  # and collate's lanes are those of the plain per-lane loop
        assert_lane_arrays_as_plain(s, BatchConfig())
    from conftest import assert_collated_lanes_as_per_scene

    assert_collated_lanes_as_per_scene(list(ds), BatchConfig())
    scene = ds[0]
    assert scene.lanes, f"{source}: the converted scene has no lanes"
    png = tmp_path / "sample.png"
    assert nlcap(["sample", str(sumo_run), "--data", str(data), "--index", "0", "-n", "3",
                  "--seed", "1", "--json", "--plot", str(png)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["scenario_id"] == scene.scenario_id and len(res["samples"]) == 3
    t0 = scene.n_past - 1
    here = scene.positions[scene.focal, t0].astype(np.float64)
    step = np.linalg.norm(scene.positions[scene.focal, t0] - scene.positions[scene.focal, t0 - 1])
    for s in res["samples"]:
        traj = np.asarray(s["trajectory"], np.float64)
        assert traj.shape == (30, 2) and np.isfinite(traj).all()
        # world frame: the first predicted point is next to the agent's real position
        # (world coordinates are hundreds to thousands of metres from the origin here)
        assert np.linalg.norm(traj[0] - here) < max(5.0, 3 * step), (source, traj[0], here)
        assert np.linalg.norm(traj - here, axis=1).max() < 150.0
        assert s["sentence"] is not None
        att = np.asarray(s["token_attention"])
        assert att.shape[0] == 30 and np.all(att >= 0)
    assert np.linalg.norm(here) > 50.0  # so that the checks above tell world from focal frame
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000

    # the plot draws the scene's real lanes (one line per lane centerline)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nlcap.viz import draw_scene

    fig, ax = plt.subplots()
    try:
        draw_scene(ax, scene)
        drawn = {tuple(np.round(ln.get_xydata()[0], 3)) for ln in ax.get_lines()}
        starts = {tuple(np.round(l.centerline[0].astype(np.float64), 3)) for l in scene.lanes}
        assert len(starts & drawn) >= 0.9 * len(starts)
    finally:
        plt.close(fig)

    # edited words on a real scene
    assert nlcap(["sample", str(sumo_run), "--data", str(data), "--index", "0", "-n", "2",
                  "--description", "SlowDown Stop", "--json"]) == 0
    edited = json.loads(capsys.readouterr().out)
    assert all(s["sentence"] == "SlowDown Stop" for s in edited["samples"])
