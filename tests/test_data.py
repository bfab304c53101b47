import json

import numpy as np
import pytest

from nlcap.data import (BatchConfig, DatasetError, add_columns, collate, load_scenes,
                        resample_polyline, resample_polylines, select_agents, write_scenes)
from nlcap.scene import from_frame
from conftest import (assert_collated_lanes_as_per_scene, assert_lane_arrays_as_plain,
                      assert_same_scenes, make_scene)


def _same(a, b):
    assert a.fingerprint() == b.fingerprint()
    for f in ("positions", "heading", "velocity", "valid"):
        assert np.array_equal(getattr(a, f), getattr(b, f))
    assert a.lanes == b.lanes
    assert a.meta == b.meta and a.track_ids == b.track_ids


def test_save_load_round_trip(tmp_path):
    scenes = [make_scene(i, n_agents=2 + i % 3, lanes=bool(i % 2)) for i in range(12)]
    summary = write_scenes(iter(scenes), tmp_path / "ds")
    assert summary["scenes"] == 12 and summary["sources"] == ["test"]
    ds = load_scenes(tmp_path / "ds")
    assert len(ds) == 12
    for a, b in zip(scenes, ds):
        _same(a, b)
    _same(ds[-1], scenes[-1])
    assert ds.verify() == summary["fingerprint"]
    assert ds.info()["agents"] == sum(s.n_agents for s in scenes)


def test_columnwise_decoder_gives_the_rowwise_scenes(sim_dataset, tmp_path):
    """``SceneDataset.scenes`` (and iteration, which uses it) decodes column by column from
    Arrow; it must give exactly the Scenes that row-by-row indexing gives, in the order
    asked for, on SUMO's lanes (junction lanes, missing neighbours) and on test scenes with
    and without lanes."""
    write_scenes([make_scene(i, n_agents=1 + i % 4, lanes=bool(i % 3)) for i in range(9)],
                 tmp_path / "ds")
    for ds in (load_scenes(sim_dataset), load_scenes(tmp_path / "ds")):
        n = len(ds)
        rows = [ds[i] for i in range(n)]
        assert_same_scenes(ds.scenes(range(n)), rows)
        assert_same_scenes(list(ds), rows)
        # a run of rows is read as a slice of the table, anything else by a gather
        assert_same_scenes(ds.scenes(range(2, n - 1)), rows[2: n - 1])
        assert_same_scenes(ds.scenes([3]), rows[3:4])
        order = [n - 1, 0, -1, 2, 2]
        assert_same_scenes(ds.scenes(order), [rows[i] for i in order])
        assert ds.scenes([]) == []
        with pytest.raises(IndexError, match=f"scene index {n} outside"):
            ds.scenes([0, n])
        assert ds.column("scenario_id") == [s.scenario_id for s in rows]
        for m in (1, 4, 9):  # the selection from its few columns, no Scene built
            assert ds.agent_slots(m) == [(s.scenario_id, s.track_ids, select_agents(s, m))
                                         for s in rows]
    assert any(ln.left_neighbor is None for s in rows[:3] for ln in s.lanes)


def test_resample_polylines_is_resample_polyline_to_the_bit():
    rng = np.random.default_rng(0)
    polys = []
    for _ in range(400):
        p = np.cumsum(rng.normal(0, 3, (int(rng.integers(2, 30)), 2)), 0)
        if rng.random() < 0.3:  # repeated points: zero-length segments
            r = int(rng.integers(0, len(p)))
            p[r: r + 3] = p[r]
        if rng.random() < 0.05:  # a polyline of one repeated point
            p[:] = p[0]
        polys.append(p.astype(np.float32))
    polys.append(np.array([[1.0, 2.0], [1.0, 2.0]], np.float32))
    for n in (1, 2, 10):
        want = np.stack([resample_polyline(p, n) for p in polys])
        got = resample_polylines(polys, n)
        assert got.dtype == want.dtype and np.array_equal(got, want), n


def test_lane_arrays_are_the_plain_loops(sim_dataset):
    """collate's lanes (all centerlines into the frame at once, one resampling of the kept
    lanes) against the per-lane loop, for SUMO's lanes and settings that keep few, many or
    no lanes."""
    ds = load_scenes(sim_dataset)
    cfgs = (BatchConfig(), BatchConfig(max_lanes=3, lane_points=2),
            BatchConfig(max_lanes=64, lane_points=7, lane_radius=15.0),
            BatchConfig(lane_radius=0.0))
    scenes = ds.scenes(range(len(ds)))
    for cfg in cfgs:
        for s in scenes:
            assert_lane_arrays_as_plain(s, cfg)
        # collate resamples every scene's lanes together: the rows of one scene at a time
        assert_collated_lanes_as_per_scene(scenes, cfg)
    assert_lane_arrays_as_plain(make_scene(0, lanes=False), BatchConfig())


def test_columnwise_decoder_names_the_bad_record(tmp_path):
    """A row that breaks the scene contract, or a corrupt field, is reported with the
    dataset, the row and the scene (the decoder is given a table edited with pyarrow, as a
    damaged file would read)."""
    import pyarrow as pa

    from nlcap.data import _table_to_scenes
    from nlcap.scene import SceneError

    write_scenes([make_scene(i) for i in range(3)], tmp_path / "ds")
    tb = load_scenes(tmp_path / "ds").hf.with_format("arrow")[[0, 1, 2]]
    steps = tb.column("n_steps").to_pylist()
    bad = tb.set_column(tb.schema.get_field_index("n_steps"), "n_steps",
                        pa.array(steps[:1] + [steps[1] + 1] + steps[2:], pa.int32()))
    with pytest.raises(DatasetError, match="ds: row 8, scene 'test-1': cannot reshape"):
        _table_to_scenes(bad, "ds", [7, 8, 9])
    foc = tb.schema.get_field_index("focal")
    bad = tb.set_column(foc, "focal", pa.array([0, 0, 7], pa.int32()))
    with pytest.raises(SceneError, match="ds: row 2, scene 'test-2': .*focal index 7"):
        _table_to_scenes(bad, "ds", [0, 1, 2])


def test_lanes_from_columns_are_checked_like_the_constructor():
    from nlcap.scene import Lane, SceneError

    pts = np.array([0, 0, 1, 0, 1, 0, 2, 0, 3, 1], np.float32)
    cols = dict(ids=["a", "b"], is_intersection=[False, True], turn_direction=["none", "left"],
                predecessors=[[], ["a"]], successors=[["b"], None],
                left_neighbor=[None, "a"], right_neighbor=["b", None])
    a, b = Lane.many(points=pts, offsets=[0, 4, 10], **cols)
    assert a == Lane("a", [[0, 0], [1, 0]], successors=("b",), right_neighbor="b",
                     turn_direction="none")
    assert b == Lane("b", [[1, 0], [2, 0], [3, 1]], True, "left", ("a",), (), "a")
    assert b.centerline.dtype == np.float32 and not b.centerline.flags.writeable
    # the errors the constructor gives, naming the lane
    for offsets, p, kw, match in (
            ([0, 2, 10], pts, {}, "lane 'a': centerline must be \\[P>=2, 2\\], got \\(1, 2\\)"),
            ([0, 4, 9], pts, {}, "lane 'b': centerline must be .* got 5 values"),
            ([0, 4, 10], np.where(np.arange(10) == 7, np.nan, pts), {}, "lane 'b': .*NaN"),
            ([0, 4, 10], pts, {"turn_direction": ["none", "sideways"]},
             "lane 'b': turn_direction 'sideways'")):
        with pytest.raises(SceneError, match=match):
            Lane.many(points=p, offsets=offsets, **{**cols, **kw})
    # values of the fields' types (as Arrow gives them): the same lanes without conversions;
    # nulls (a damaged file) are converted as the constructor converts them
    assert Lane.many(points=pts, offsets=[0, 4, 10], typed=True, **cols) == [a, b]
    nulls = {**cols, "ids": [None, "b"], "successors": [[None], None]}
    for typed in (False, True):
        got = Lane.many(points=pts, offsets=[0, 4, 10], typed=typed, **nulls)
        assert got[0] == Lane(None, [[0, 0], [1, 0]], successors=(None,), right_neighbor="b",
                              turn_direction="none")
        assert got[0].id == "None" and got[0].successors == ("None",)
    with pytest.raises(SceneError, match="centerline must be"):
        Lane("a", [[0, 0]])
    assert Lane.many([], pts, [0], [], [], [], [], [], []) == []


def test_write_refuses_existing_and_is_atomic(tmp_path):
    out = tmp_path / "ds"
    write_scenes([make_scene(0)], out)
    with pytest.raises(DatasetError, match="already exists"):
        write_scenes([make_scene(1)], out)

    def broken():
        yield make_scene(2)
        raise RuntimeError("simulator crashed")

    with pytest.raises(RuntimeError):
        write_scenes(broken(), out, overwrite=True)
    # the old dataset is untouched and no temporary folder is left behind
    assert load_scenes(out)[0].scenario_id == "test-0"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_empty_and_missing(tmp_path):
    with pytest.raises(DatasetError, match="no scenes"):
        write_scenes([], tmp_path / "e")
    assert not (tmp_path / "e").exists()
    with pytest.raises(DatasetError, match="not an nlcap dataset"):
        load_scenes(tmp_path)


def test_add_columns(tmp_path):
    write_scenes([make_scene(i) for i in range(3)], tmp_path / "ds")
    add_columns(tmp_path / "ds", {"descriptions": [[["Stop"]], [], [["TurnLeft", "Agent#2"]]]})
    ds = load_scenes(tmp_path / "ds")
    assert ds.column("descriptions")[2] == [["TurnLeft", "Agent#2"]]
    assert "descriptions" in json.loads((tmp_path / "ds" / "nlcap.json").read_text())["columns"]
    with pytest.raises(DatasetError, match="has 2 values for 3 scenes"):
        add_columns(tmp_path / "ds", {"x": [1, 2]})


def test_select_agents_focal_first_then_nearest():
    s = make_scene(0, n_agents=5)
    sel = select_agents(s, 4)
    assert sel[0] == s.focal and len(sel) == 4
    t0 = s.n_past - 1
    d = [np.linalg.norm(s.positions[i, t0] - s.positions[0, t0]) for i in sel[1:]]
    assert d == sorted(d)


def test_collate_shapes_masks_and_frame():
    scenes = [make_scene(i, n_agents=2 + i) for i in range(3)]
    b = collate(scenes, BatchConfig(max_agents=4, max_lanes=8, lane_points=5))
    assert tuple(b.past.shape) == (3, 4, 20, 2) and tuple(b.future.shape) == (3, 4, 30, 2)
    assert tuple(b.lanes.shape) == (3, 8, 5, 2)
    assert b.agent_mask.tolist()[0] == [True, True, False, False]
    assert b.lane_mask[0].sum() == 2 and b.lane_attr[0, 1].tolist() == [1, 1, 0, 0]
    # focal at t = 0 is the origin; padding is zero
    assert np.allclose(b.past[:, 0, -1].numpy(), 0, atol=1e-4)
    assert float(b.past[0, 2:].abs().sum()) == 0.0
    # back to the world frame
    s = scenes[1]
    w = from_frame(b.future[1, 0].numpy(), b.origin[1].numpy(), float(b.yaw[1]))
    assert np.allclose(w, s.positions[0, s.n_past:], atol=1e-3)
    with pytest.raises(ValueError, match="different"):
        collate([make_scene(0), make_scene(1, n_past=10, n_future=40)])


def test_collate_tokens():
    toks = [np.array([[1, 5, 2], [1, 6, 7]]), None]
    b = collate([make_scene(0), make_scene(1)], tokens=toks)
    assert tuple(b.tokens.shape) == (2, 4, 3)
    assert b.has_tokens.tolist() == [[True, True, False, False], [False] * 4]


def test_resample_polyline():
    r = resample_polyline(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 5)
    assert np.allclose(r, [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]])


def test_gc_paused_restores_the_collector():
    import gc

    from nlcap.data import gc_paused

    assert gc.isenabled()
    with gc_paused():
        assert not gc.isenabled()
        with gc_paused():  # nested: the outer pause holds
            assert not gc.isenabled()
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(KeyError):
        with gc_paused():
            raise KeyError("x")
    assert gc.isenabled()
    gc.disable()
    try:
        with gc_paused():
            pass
        assert not gc.isenabled()  # it was off before: it stays off
    finally:
        gc.enable()
