"""Plots: the sample figure draws what it is given, on the stated scales."""

import numpy as np

from conftest import make_scene

from nlcap.model.predictor import ScenePrediction
from nlcap.viz import _extent, plot_samples


def _pred(scene, n=3, far=0.0):
    t = scene.n_future
    start = scene.positions[: scene.n_agents, scene.n_past - 1].astype(np.float64)
    steps = np.arange(1, t + 1)[None, None, :, None]
    traj = start[:, None, None, :] + steps * np.array([1.0, 0.5])
    traj = np.repeat(traj, n, axis=1)
    traj[0, -1, -1] += far  # one sample's end far away
    words = [[["LaneKeep"], ["SlowDown", "Stop"], []][:n] for _ in range(scene.n_agents)]
    att = np.full((scene.n_agents, n, t, 10), 0.0)
    att[..., :4] = 0.25
    return ScenePrediction(scenario_id=scene.scenario_id, agent_index=list(range(scene.n_agents)),
                           track_ids=list(scene.track_ids), trajectories=traj, sentences=words,
                           token_ids=None, token_attention=att, agent_attention=None,
                           fixed=[False] * scene.n_agents)


def test_the_view_holds_every_sample(tmp_path):
    """The view was a fixed 50 m around the focal agent: a sample or an agent farther away
    fell outside it; it now fits the agents and samples (10 m margin, at least 20 m)."""
    sc = make_scene(0, n_agents=3)
    p = _pred(sc, far=150.0)
    samples = np.zeros((sc.n_agents, 3, sc.n_future, 2))
    samples[:] = p.trajectories
    (cx, cy), r = _extent(sc, samples, 10.0, 20.0)
    pts = np.concatenate([sc.positions[sc.valid], samples.reshape(-1, 2)])
    assert (np.abs(pts - [cx, cy]) <= r - 10.0 + 1e-9).all()
    assert _extent(sc.replace(positions=sc.positions * 0.0), None, 10.0, 20.0)[1] == 20.0
    out = plot_samples(sc, p, tmp_path / "s.png")
    assert out.stat().st_size > 10_000
    # a plain decoder's prediction (no sentences): the scene alone
    q = _pred(sc)
    q.sentences, q.token_attention = None, None
    assert plot_samples(sc, q, tmp_path / "t.png").stat().st_size > 5_000


def test_agents_without_samples_do_not_widen_the_view(tmp_path, monkeypatch):
    """plot_samples filled the agents outside the selection with zero samples: a scene far
    from the origin got a view from (0, 0) to the scene, kilometres wide."""
    import nlcap.viz as V

    sc = make_scene(1, n_agents=3)
    sc = sc.replace(positions=sc.positions + np.float32([5000.0, 3000.0]))
    p = _pred(sc)
    keep = [0, 1]  # as if the model had selected two of the three agents
    p.agent_index, p.track_ids = keep, [sc.track_ids[k] for k in keep]
    p.trajectories, p.sentences = p.trajectories[keep], p.sentences[:2]
    p.token_attention, p.fixed = p.token_attention[keep], p.fixed[:2]
    seen = {}
    real = V._extent
    monkeypatch.setattr(V, "_extent", lambda *a: seen.setdefault("r", real(*a)))
    plot_samples(sc, p, tmp_path / "s.png")
    (cx, cy), r = seen["r"]
    assert r < 500 and abs(cx - 5000) < 500 and abs(cy - 3000) < 500
