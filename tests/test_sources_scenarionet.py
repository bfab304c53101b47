"""ScenarioNet reader: the restricted unpickler and the real nuScenes samples."""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from nlcap.cli import main
from nlcap.data import load_scenes, write_scenes
from nlcap.sources import get_reader
from nlcap.sources.common import BadInput, Window
from nlcap.sources.scenarionet import load_pickle, safe_load

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
SN = REAL / "scenarionet"
needs_real = pytest.mark.skipif(not SN.is_dir(), reason=f"real samples absent ({SN})")
reader = get_reader("scenarionet")


def _scenario(T=100, obj="VEHICLE", nan_at=None, dataset="nuscenes", cti=None):
    t = np.arange(T, dtype=np.float64)
    tracks = {}
    for k, tid in enumerate(("ego", "car1", "ped")):
        pos = np.stack([t * (k + 1), np.full(T, float(k)), np.zeros(T)], axis=1)
        if nan_at and nan_at[0] == tid:
            pos[nan_at[1], 0] = np.nan
        tracks[tid] = {"type": obj if tid == "car1" else ("PEDESTRIAN" if tid == "ped" else "VEHICLE"),
                       "state": {"position": pos, "heading": np.zeros(T),
                                 "velocity": np.tile([10.0 * (k + 1), 0.0], (T, 1)),
                                 "valid": np.ones(T)},
                       "metadata": {"track_length": T}}
    md = {"dataset": dataset, "sdc_id": "ego", "sample_rate": 0.1, "ts": t * 0.1,
          "object_summary": {"types": {"VEHICLE", "PEDESTRIAN"}}}
    if cti is not None:
        md["current_time_index"] = cti
        md["tracks_to_predict"] = {"car1": {"track_id": "car1", "track_index": 1}}
    feats = {"l1": {"type": "LANE_SURFACE_STREET", "polyline": [(0.0, 0.0, 0.0), (5.0, 0.0, 0.0)],
                    "entry_lanes": ["l0"], "exit_lanes": ["l2"],
                    "left_neighbor": [{"feature_id": "l3"}], "right_neighbor": []},
             "r1": {"type": "ROAD_LINE_SOLID_SINGLE_WHITE", "polyline": np.zeros((3, 3))}}
    return {"id": "syn-1", "version": "x", "length": T, "metadata": md, "tracks": tracks,
            "map_features": feats, "dynamic_map_states": {}}


def _dump(path: Path, obj) -> Path:
    path.write_bytes(pickle.dumps(obj, protocol=4))
    return path


class Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickle_that_would_run_a_command_is_refused(tmp_path):
    marker = tmp_path / "PWNED"
    d = _scenario()
    d["metadata"]["payload"] = Evil(marker)
    f = _dump(tmp_path / "evil.pkl", d)
    with pytest.raises(BadInput, match=r"evil.pkl: disallowed class (posix|os|nt)\.system"):
        list(reader.scenes(f))
    assert not marker.exists()
    # the plain pickle module would have run it: the test's pickle is really dangerous
    pickle.loads(f.read_bytes())
    assert marker.exists()


@pytest.mark.parametrize("obj", [
    (lambda m: __import__("collections").OrderedDict(a=1)),
    (lambda m: __import__("pathlib").PurePosixPath("/etc")),
])
def test_other_classes_are_refused(tmp_path, obj):
    f = _dump(tmp_path / "c.pkl", {"id": "x", "extra": obj(None)})
    with pytest.raises(BadInput, match="disallowed class"):
        load_pickle(f)


def test_builtins_that_are_functions_are_refused():
    payload = b"cbuiltins\neval\n(S'1+1'\ntR."  # protocol 0: builtins.eval('1+1')
    with pytest.raises(pickle.UnpicklingError, match="disallowed class builtins.eval"):
        safe_load(payload)


def test_numpy_arrays_and_sets_load():
    obj = {"a": np.arange(5.0), "s": {1, 2}, "f": frozenset({3}), "n": np.float32(2.5),
           "o": np.array([{"x": 1}], dtype=object)}
    back = safe_load(pickle.dumps(obj, protocol=4))
    np.testing.assert_array_equal(back["a"], obj["a"])
    assert back["s"] == {1, 2} and back["f"] == frozenset({3}) and back["n"] == np.float32(2.5)
    assert back["o"][0] == {"x": 1}


def test_synthetic_scenario_and_protocol_window(tmp_path):
    f = _dump(tmp_path / "sd_a.pkl", _scenario())
    (s,) = list(reader.scenes(f))
    assert (s.n_past, s.n_future) == (21, 60)  # nuScenes: 2 s + 6 s at 10 Hz
    assert s.track_ids[s.focal] == "ego" and s.agent_types == ("vehicle", "vehicle", "pedestrian")
    np.testing.assert_allclose(s.velocity[1, 1:], np.tile([20.0, 0.0], (80, 1)), rtol=1e-6)
    (lane,) = s.lanes
    assert (lane.predecessors, lane.successors, lane.left_neighbor) == (("l0",), ("l2",), "l3")
    f = _dump(tmp_path / "sd_b.pkl", _scenario(T=91, dataset="waymo", cti=10))
    (s,) = list(reader.scenes(f))
    assert (s.n_past, s.n_future) == (11, 80) and s.track_ids[s.focal] == "car1"
    scenes = list(reader.scenes(tmp_path / "sd_a.pkl", Window(past=10, future=20, stride=25)))
    assert [x.scenario_id for x in scenes] == ["syn-1@0", "syn-1@25", "syn-1@50"]


def test_bad_contents(tmp_path):
    f = _dump(tmp_path / "t.pkl", _scenario(obj="SPACESHIP"))
    with pytest.raises(BadInput, match="t.pkl: track car1: unknown object type 'SPACESHIP'"):
        list(reader.scenes(f))
    f = _dump(tmp_path / "n.pkl", _scenario(nan_at=("ped", 7)))
    with pytest.raises(BadInput, match=r"n.pkl: track ped: step 7: position is not finite "
                                       r"\(\[nan, 2.0\]\)"):
        list(reader.scenes(f))
    (tmp_path / "e.pkl").write_bytes(b"")
    with pytest.raises(BadInput, match="e.pkl: empty file"):
        list(reader.scenes(tmp_path / "e.pkl"))
    (tmp_path / "x.pkl").write_bytes(pickle.dumps(_scenario())[:200])
    with pytest.raises(BadInput, match="x.pkl: corrupt pickle"):
        list(reader.scenes(tmp_path / "x.pkl"))
    f = _dump(tmp_path / "l.pkl", [1, 2])
    with pytest.raises(BadInput, match="not a ScenarioDescription dict"):
        list(reader.scenes(f))


def test_cli_skip_bad_with_evil_pickle(tmp_path, capsys):
    d = tmp_path / "in"
    d.mkdir()
    _dump(d / "sd_good.pkl", _scenario())
    marker = tmp_path / "PWNED"
    _dump(d / "sd_evil.pkl", {"x": Evil(marker)})
    _dump(d / "dataset_summary.pkl", {"sd_good.pkl": {}})  # index files are not scenarios
    rc = main(["convert", "--source", "scenarionet", str(d), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "disallowed class" in err and "Traceback" not in err
    rc = main(["convert", "--source", "scenarionet", str(d), "--out", str(tmp_path / "o"),
               "--skip-bad", "--json"])
    out = capsys.readouterr().out
    import json

    s = json.loads(out)
    assert rc == 0 and (s["read"], s["converted"], s["skipped_bad"]) == (2, 1, 1)
    assert not marker.exists()


@needs_real
def test_real_scenes(tmp_path):
    rs = list(reader.results(SN))
    assert sorted(r.item for r in rs) == [
        "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0061.pkl",
        "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0103.pkl",
        "nuscenes_1/sd_nuscenes_v1.0-mini_scene-0553.pkl",
        "nuscenes_1/sd_nuscenes_v1.0-mini_scene-0655.pkl"]
    scenes = [s for r in rs for s in r.scenes]
    assert len(scenes) == 4
    for s in scenes:
        assert s.lanes and s.track_ids[s.focal] == "ego" and s.meta["dataset"] == "nuscenes"
        assert (s.n_past, s.n_future, s.dt) == (21, 60, 0.1)
    raw = load_pickle(SN / "nuscenes_0" / "sd_nuscenes_v1.0-mini_scene-0061.pkl")
    s = next(x for x in scenes if x.scenario_id == "scene-0061")
    ego = raw["tracks"]["ego"]["state"]
    np.testing.assert_array_equal(s.positions[s.focal], ego["position"][:81, :2].astype(np.float32))
    np.testing.assert_array_equal(s.heading[s.focal], ego["heading"][:81].astype(np.float32))
    n_lanes = sum(1 for f in raw["map_features"].values() if f["type"].startswith("LANE"))
    assert len(s.lanes) == n_lanes
    write_scenes(scenes, tmp_path / "ds")
    assert [x.fingerprint() for x in load_scenes(tmp_path / "ds")] == \
        [x.fingerprint() for x in scenes]


# ------------------------------------------------------------ review fixes (readers)
@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_numpy_pickles_of_every_protocol_load(tmp_path, protocol):
    """Protocol 5 pickles arrays as numpy._core.numeric._frombuffer, protocol 2 bytes as
    _codecs.encode(str, 'latin1'): both were refused as disallowed classes."""
    obj = {"a": np.arange(6.0).reshape(2, 3), "fo": np.asfortranarray(np.ones((2, 3))),
           "i": np.arange(4, dtype=np.int32), "n": np.float32(2.5), "s": {1, 2},
           "f": frozenset({3}), "b": b"\xff\x00", "o": np.array([{"x": 1}], dtype=object)}
    back = safe_load(pickle.dumps(obj, protocol=protocol))
    for k in ("a", "fo", "i"):
        assert back[k].dtype == obj[k].dtype
        np.testing.assert_array_equal(back[k], obj[k])
    assert back["n"] == np.float32(2.5) and back["s"] == {1, 2} and back["f"] == frozenset({3})
    assert back["b"] == b"\xff\x00" and back["o"][0] == {"x": 1}
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    f = tmp_path / "a" / "sd.pkl"
    f.write_bytes(pickle.dumps(_scenario(), protocol=protocol))
    (s,) = list(reader.scenes(f))
    (want,) = list(reader.scenes(_dump(tmp_path / "b" / "sd.pkl", _scenario())))
    assert s.fingerprint() == want.fingerprint()


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_command_pickle_refused_in_every_protocol(tmp_path, protocol):
    marker = tmp_path / "PWNED"
    d = _scenario()
    d["metadata"]["payload"] = Evil(marker)
    f = tmp_path / "evil.pkl"
    f.write_bytes(pickle.dumps(d, protocol=protocol))
    with pytest.raises(BadInput, match=r"disallowed class (posix|os|nt)\.system"):
        list(reader.scenes(f))
    assert not marker.exists()


@pytest.mark.parametrize("payload, match", [
    (b"c_codecs\nencode\n(S'abc'\nS'utf-16'\ntR.", r"only allowed as \(str, 'latin1'\)"),
    (b"c_codecs\nencode\n(I5\nS'latin1'\ntR.", r"only allowed as \(str, 'latin1'\)"),
    (b"c_codecs\ndecode\n(S'abc'\nS'latin1'\ntR.", r"disallowed class _codecs\.decode"),
    (b"cnumpy._core.numeric\nfrombuffer\n(S'abc'\ntR.", r"disallowed class numpy"),
    (b"cnumpy._core.numeric\n_frombuffer\n(S'abc'\nI1\n(I3\ntS'C'\ntR.", r"not allowed"),
])
def test_new_allowed_globals_are_narrow(payload, match):
    with pytest.raises(pickle.UnpicklingError, match=match):
        safe_load(payload)


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["tracks"]["ego"]["state"].update(heading=np.array(["x"] * 100)),
     r"track ego: heading is not numeric"),
    (lambda d: d["tracks"]["car1"]["state"].update(velocity=np.array([["x", "y"]] * 100)),
     r"track car1: velocity is not numeric"),
    (lambda d: d.update(length="long"), r"length is not an integer: 'long'"),
    (lambda d: d["metadata"].update(current_time_index="x"),
     r"metadata current_time_index is not an integer: 'x'"),
    (lambda d: d["metadata"].update(current_time_index=100),
     r"metadata current_time_index 100 is outside 0..99"),
    (lambda d: d["metadata"].update(sample_rate="fast"),
     r"metadata sample_rate is not a positive number of seconds: 'fast'"),
    (lambda d: d["metadata"].update(tracks_to_predict=5),
     r"metadata tracks_to_predict is a int \(5\), not a dict or list"),
    (lambda d: d["metadata"].update(objects_of_interest=5),
     r"metadata objects_of_interest is a int \(5\), not a dict or list"),
    (lambda d: d["tracks"]["ego"]["state"]["heading"].__setitem__(5, np.inf),
     r"track ego: step 5: heading is not finite \(inf\)"),
    (lambda d: d["tracks"]["car1"]["state"]["velocity"].__setitem__((3, 0), np.nan),
     r"track car1: step 3: velocity is not finite \(\[nan, 0.0\]\)"),
    (lambda d: d["metadata"].update(scenario_token=np.arange(3)),
     r"metadata.scenario_token is a ndarray, expected a string"),
    (lambda d: d["metadata"].update(scenario_token=b"\xff"),
     r"metadata.scenario_token: bytes that are not UTF-8"),
])
def test_bad_values_are_bad_input_naming_the_key(tmp_path, edit, match):
    """These escaped as raw ValueError / TypeError (a run with skip_bad stopped), or (inf
    heading, NaN velocity) were reported as a position problem."""
    d = _scenario()
    edit(d)
    f = _dump(tmp_path / "bad.pkl", d)
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(f))
    assert str(e.value).startswith(str(f))
    # convert(skip_bad=True) counts it and converts the good file beside it
    from nlcap.sources import convert

    _dump(tmp_path / "good.pkl", _scenario())
    rep = convert(reader, tmp_path, tmp_path / "out", skip_bad=True)
    assert (rep.read, rep.converted, len(rep.skipped), rep.skipped[0]["kind"]) == (2, 1, 1, "bad")


def test_non_finite_value_at_an_invalid_step_is_ignored(tmp_path):
    d = _scenario()
    st = d["tracks"]["car1"]["state"]
    st["valid"][4] = 0
    st["heading"][4] = np.inf
    st["velocity"][4] = np.nan
    (s,) = list(reader.scenes(_dump(tmp_path / "ok.pkl", d)))
    assert not s.valid[1, 4]


def test_stored_velocity_is_not_used(tmp_path):
    """ScenarioNet's velocity is a forward difference (nuScenes): at t = 0 it holds the next,
    future position. The scene's velocity is the causal one from the positions."""
    d = _scenario()
    st = d["tracks"]["ego"]["state"]
    t = np.arange(100, dtype=np.float64)
    st["position"][:, 0] = 0.5 * t ** 2 * 0.01  # accelerating
    fwd = np.zeros((100, 2))
    fwd[:-1] = np.diff(st["position"][:, :2], axis=0) / 0.1
    st["velocity"] = fwd
    (s,) = list(reader.scenes(_dump(tmp_path / "v.pkl", d)))
    t0 = s.n_past - 1
    back = (st["position"][t0, :2] - st["position"][t0 - 1, :2]) / 0.1
    np.testing.assert_allclose(s.velocity[s.focal, t0], back, rtol=1e-5)
    assert not np.allclose(s.velocity[s.focal, t0], fwd[t0], rtol=1e-3)


def test_real_pickle_redumped_with_protocols_2_and_5(tmp_path):
    from conftest import real_data

    src = real_data("scenarionet") / "nuscenes_0" / "sd_nuscenes_v1.0-mini_scene-0061.pkl"
    raw = load_pickle(src)
    (want,) = list(reader.scenes(src))
    for protocol in (2, 5):
        f = tmp_path / f"p{protocol}" / src.name
        f.parent.mkdir()
        f.write_bytes(pickle.dumps(raw, protocol=protocol))
        (got,) = list(reader.scenes(f))
        assert got.fingerprint() == want.fingerprint()


def test_real_velocity_is_causal():
    from conftest import real_data

    for s in reader.scenes(real_data("scenarionet")):
        t0 = s.n_past - 1
        m = s.valid[:, t0] & s.valid[:, t0 - 1]
        back = (s.positions[m, t0].astype(np.float64) - s.positions[m, t0 - 1]) / s.dt
        np.testing.assert_allclose(s.velocity[m, t0], back, atol=2e-3)


def test_scenario_token_becomes_a_json_value(tmp_path):
    """A bytes or numpy token crashed the dataset write (json.dumps of the meta) with a
    traceback, even with --skip-bad."""
    from nlcap.sources import convert

    for k, tok in enumerate((b"abc", np.int64(7), np.str_("t"), None)):
        d = _scenario()
        d["id"] = f"syn-{k}"
        d["metadata"]["scenario_token"] = tok
        (s,) = list(reader.scenes(_dump(tmp_path / f"t{k}.pkl", d)))
        assert s.meta["scenario_token"] == (tok.decode() if isinstance(tok, bytes) else
                                            (tok.item() if tok is not None else None))
    rep = convert(reader, tmp_path, tmp_path / "out")
    assert rep.converted == 4


def test_a_track_without_heading_gets_it_from_its_positions(tmp_path):
    """It got heading 0 (world +x): the ego of a real nuScenes scene ended 109 deg off its
    direction of travel."""
    d = _scenario()
    st = d["tracks"]["car1"]["state"]
    del st["heading"]
    t = np.arange(100, dtype=np.float64)
    st["position"] = np.stack([t * 0.0 + 3.0, -t, np.zeros(100)], axis=1)  # south
    (s,) = list(reader.scenes(_dump(tmp_path / "h.pkl", d)))
    k = s.track_ids.index("car1")
    np.testing.assert_allclose(s.heading[k, 1:], -np.pi / 2, atol=1e-6)
    assert s.meta["heading_from_positions"] == ["car1"]
    assert "heading_from_positions" not in list(reader.scenes(_dump(tmp_path / "g.pkl",
                                                                    _scenario())))[0].meta


def test_finer_types_from_the_track_metadata(tmp_path):
    """nuScenes buses, trucks and motorcycles arrive as VEHICLE / CYCLIST; their own class in
    the track's metadata gives the Scene's bus / truck / motorcycle."""
    d = _scenario()
    d["tracks"]["car1"]["metadata"]["type"] = "vehicle.bus.rigid"
    d["tracks"]["ego"]["metadata"]["type"] = "vehicle.car"
    (s,) = list(reader.scenes(_dump(tmp_path / "t.pkl", d)))
    types = dict(zip(s.track_ids, s.agent_types))
    assert types == {"ego": "vehicle", "car1": "bus", "ped": "pedestrian"}
    d["tracks"]["car1"].update(type="CYCLIST")
    d["tracks"]["car1"]["metadata"]["type"] = "vehicle.motorcycle"
    (s,) = list(reader.scenes(_dump(tmp_path / "t.pkl", d)))
    assert dict(zip(s.track_ids, s.agent_types))["car1"] == "motorcycle"
    d["tracks"]["car1"]["metadata"]["type"] = "vehicle.truck"  # a CYCLIST stays one
    (s,) = list(reader.scenes(_dump(tmp_path / "t.pkl", d)))
    assert dict(zip(s.track_ids, s.agent_types))["car1"] == "cyclist"
