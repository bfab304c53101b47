"""Argoverse 2 reader: the real scenario and broken parquet files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from nlcap.data import load_scenes, write_scenes
from nlcap.sources import get_reader
from nlcap.sources.common import BadInput

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
AV2 = REAL / "argoverse2"
needs_real = pytest.mark.skipif(not AV2.is_dir(), reason=f"real samples absent ({AV2})")
reader = get_reader("argoverse2")
SID = "abc"


def _table(T=110, types=("vehicle", "pedestrian"), nan_row=None, drop=None):
    rows = {k: [] for k in ("observed", "track_id", "object_type", "object_category", "timestep",
                            "position_x", "position_y", "heading", "velocity_x", "velocity_y",
                            "scenario_id", "num_timestamps", "focal_track_id", "city")}
    for k, typ in enumerate(types):
        for t in range(T):
            for c, v in (("observed", t < 50), ("track_id", f"tr{k}"), ("object_type", typ),
                         ("object_category", 3 if k == 0 else 1), ("timestep", t),
                         ("position_x", float(t)), ("position_y", float(k)), ("heading", 0.0),
                         ("velocity_x", 10.0), ("velocity_y", 0.0), ("scenario_id", SID),
                         ("num_timestamps", T), ("focal_track_id", "tr0"), ("city", "austin")):
                rows[c].append(v)
    if nan_row is not None:
        rows["position_x"][nan_row] = float("nan")
    if drop:
        del rows[drop]
    return pa.table(rows)


def _map(path: Path):
    path.write_text(json.dumps({"drivable_areas": {}, "pedestrian_crossings": {}, "lane_segments": {
        "1": {"id": 1, "centerline": [{"x": 0, "y": 0, "z": 0}, {"x": 10, "y": 0, "z": 0}],
              "is_intersection": False, "predecessors": [], "successors": [2],
              "left_neighbor_id": None, "right_neighbor_id": 3, "lane_type": "VEHICLE"},
        "2": {"id": 2, "centerline": [{"x": 10, "y": 0, "z": 0}, {"x": 15, "y": 0, "z": 0},
                                      {"x": 15, "y": 5, "z": 0}],
              "is_intersection": True, "predecessors": [1], "successors": [],
              "left_neighbor_id": None, "right_neighbor_id": None, "lane_type": "VEHICLE"}}}))


def test_synthetic_scenario_with_map(tmp_path):
    pq.write_table(_table(), tmp_path / f"scenario_{SID}.parquet")
    _map(tmp_path / f"log_map_archive_{SID}.json")
    (r,) = list(reader.results(tmp_path))
    (s,) = r.scenes
    assert (s.n_steps, s.n_past, s.scenario_id) == (110, 50, SID)
    assert s.track_ids[s.focal] == "tr0" and s.agent_types == ("vehicle", "pedestrian")
    np.testing.assert_array_equal(s.velocity[0, 0], [10.0, 0.0])
    lanes = {ln.id: ln for ln in s.lanes}
    assert lanes["1"].successors == ("2",) and lanes["1"].right_neighbor == "3"
    assert lanes["2"].is_intersection and lanes["2"].turn_direction == "left"
    assert lanes["1"].turn_direction == "none"


def test_missing_map_is_noted(tmp_path):
    pq.write_table(_table(), tmp_path / f"scenario_{SID}.parquet")
    (r,) = list(reader.results(tmp_path))
    assert not r.skipped and r.scenes[0].lanes == () and "no static map JSON" in r.notes[0]


@pytest.mark.parametrize("kw, match", [
    ({"types": ("vehicle", "dragon")}, r"row 110: unknown object_type 'dragon'"),
    ({"nan_row": 7}, r"row 7: position is not finite"),
    ({"drop": "heading"}, r"missing column\(s\) heading"),
])
def test_bad_tables(tmp_path, kw, match):
    f = tmp_path / "scenario_x.parquet"
    pq.write_table(_table(**kw), f)
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(f))
    assert str(e.value).startswith(str(f))


def test_unreadable_and_empty(tmp_path):
    (tmp_path / "scenario_e.parquet").write_bytes(b"")
    with pytest.raises(BadInput, match="empty file"):
        list(reader.scenes(tmp_path / "scenario_e.parquet"))
    (tmp_path / "scenario_g.parquet").write_bytes(b"not a parquet file at all")
    with pytest.raises(BadInput, match="unreadable parquet"):
        list(reader.scenes(tmp_path / "scenario_g.parquet"))


@needs_real
def test_real_scenario(tmp_path):
    f = next(AV2.glob("scenario_*.parquet"))
    tb = pq.read_table(f)
    (s,) = list(reader.scenes(AV2))
    assert (s.n_steps, s.n_past, s.n_future) == (110, 50, 60)
    assert s.track_ids[s.focal] == tb.column("focal_track_id")[0].as_py()
    assert s.n_agents == len(set(tb.column("track_id").to_pylist())) == 58
    assert s.valid.sum() == tb.num_rows
    assert len(s.lanes) == 71
    # positions equal the parquet's at every observed step of the focal track
    tid = tb.column("track_id").to_numpy(zero_copy_only=False)
    sel = tid == s.track_ids[s.focal]
    steps = tb.column("timestep").to_numpy()[sel]
    want = np.stack([tb.column("position_x").to_numpy()[sel],
                     tb.column("position_y").to_numpy()[sel]], 1).astype(np.float32)
    np.testing.assert_array_equal(s.positions[s.focal, steps], want)
    write_scenes([s], tmp_path / "ds")
    (back,) = list(load_scenes(tmp_path / "ds"))
    assert back.fingerprint() == s.fingerprint()


@needs_real
def test_real_missing_column_copy(tmp_path):
    f = next(AV2.glob("scenario_*.parquet"))
    tb = pq.read_table(f).drop_columns(["position_y"])
    pq.write_table(tb, tmp_path / f.name)
    shutil.copy(next(AV2.glob("log_map_archive_*.json")), tmp_path)
    with pytest.raises(BadInput, match="missing column.*position_y"):
        list(reader.scenes(tmp_path))


# ------------------------------------------------------------ review fixes (readers)
def _set(tb, name, values):
    return tb.set_column(tb.column_names.index(name), name, pa.array(values))


@pytest.mark.parametrize("name, values, match", [
    ("position_x", lambda v: [str(x) for x in v[:-1]] + ["abc"],
     r"row 219: position_x is not a number: 'abc'"),
    ("heading", lambda v: ["0.0"] * 5 + ["north"] + ["0.0"] * (len(v) - 6),
     r"row 5: heading is not a number: 'north'"),
    ("timestep", lambda v: [float(x) for x in v[:7]] + [7.5] + [float(x) for x in v[8:]],
     r"row 7: timestep is not an integer: 7.5"),
    ("object_category", lambda v: [str(x) for x in v[:3]] + ["x"] + [str(x) for x in v[4:]],
     r"row 3: object_category is not an integer: 'x'"),
    ("track_id", lambda v: v[:4] + [""] + v[5:], r"row 4: track_id is empty"),  # was a track ""
])
def test_numeric_column_that_does_not_cast(tmp_path, name, values, match):
    """A numeric column stored as strings with one non-number escaped as a raw ValueError
    (convert with skip_bad stopped and read nothing); a float timestep was truncated."""
    tb = _table()
    pq.write_table(_set(tb, name, values(tb.column(name).to_pylist())), tmp_path / "a.parquet")
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(tmp_path / "a.parquet"))
    assert str(e.value).startswith(str(tmp_path / "a.parquet"))
    from nlcap.sources import convert

    pq.write_table(tb, tmp_path / "b.parquet")
    rep = convert(reader, tmp_path, tmp_path / "out", skip_bad=True)
    assert (rep.read, rep.converted, rep.skipped[0]["kind"]) == (2, 1, "bad")


def test_numeric_columns_stored_as_strings_that_cast_load(tmp_path):
    tb = _table()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    pq.write_table(tb, tmp_path / "a" / "s.parquet")
    for name in ("position_x", "velocity_y", "timestep"):
        tb = _set(tb, name, [str(x) for x in tb.column(name).to_pylist()])
    pq.write_table(tb, tmp_path / "b" / "s.parquet")
    (want,) = list(reader.scenes(tmp_path / "a"))
    (got,) = list(reader.scenes(tmp_path / "b"))
    assert got.fingerprint() == want.fingerprint()


def _map_doc(edit):
    doc = {"lane_segments": {
        "1": {"id": 1, "centerline": [{"x": 0, "y": 0}, {"x": 10, "y": 0}],
              "is_intersection": False, "predecessors": [], "successors": [2]},
        "2": {"id": 2, "centerline": [{"x": 10, "y": 0}, {"x": 15, "y": 0}],
              "is_intersection": False, "predecessors": [1], "successors": []}}}
    edit(doc["lane_segments"])
    return json.dumps(doc)


@pytest.mark.parametrize("edit, match", [
    (lambda s: s["1"]["centerline"][1].update(x="abc"),
     r"lane segment 1: centerline x/y is not a number"),
    (lambda s: s["2"].update(successors=5),
     r"lane segment 2: successors is a int \(5\), not a list"),
    (lambda s: s["1"].update(predecessors="12"),
     r"lane segment 1: predecessors is a str \('12'\), not a list"),
    (lambda s: s["2"].update(is_intersection="false"),
     r"lane segment 2: is_intersection is 'false', not a JSON true / false"),
    # these became lane ids "None" and "{'x': 1}": links to lanes that do not exist
    (lambda s: s["2"].update(predecessors=[None, 1]),
     r"lane segment 2: predecessors holds None, not a lane id"),
    (lambda s: s["1"].update(left_neighbor_id={"x": 1}),
     r"lane segment 1: left_neighbor_id holds \{'x': 1\}, not a lane id"),
    (lambda s: s["1"].update(successors=[2.5]),
     r"lane segment 1: successors holds 2.5, not a lane id"),
])
def test_bad_map_values(tmp_path, edit, match):
    pq.write_table(_table(), tmp_path / f"scenario_{SID}.parquet")
    m = tmp_path / f"log_map_archive_{SID}.json"
    m.write_text(_map_doc(edit))
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(tmp_path))
    assert str(e.value).startswith(str(m))


def test_one_point_lanes_are_counted(tmp_path):
    pq.write_table(_table(), tmp_path / f"scenario_{SID}.parquet")
    (tmp_path / f"log_map_archive_{SID}.json").write_text(
        _map_doc(lambda s: s["2"].update(centerline=[{"x": 1, "y": 1}])))
    (s,) = list(reader.scenes(tmp_path))
    assert [ln.id for ln in s.lanes] == ["1"] and s.meta["lanes_too_short"] == 1
    _map(tmp_path / f"log_map_archive_{SID}.json")
    (s,) = list(reader.scenes(tmp_path))
    assert len(s.lanes) == 2 and "lanes_too_short" not in s.meta


def test_another_scenarios_map_is_not_used(tmp_path):
    """A scenario without its own map got the folder's only other map, silently."""
    pq.write_table(_table(), tmp_path / f"scenario_{SID}.parquet")
    _map(tmp_path / "log_map_archive_other.json")
    with pytest.raises(BadInput, match=r"scenario_abc.parquet: scenario abc has no map "
                                       r"log_map_archive_abc.json beside it; the folder has "
                                       r"only other scenarios' maps: log_map_archive_other.json"):
        list(reader.scenes(tmp_path))
    _map(tmp_path / f"log_map_archive_{SID}.json")  # its own map: used
    (s,) = list(reader.scenes(tmp_path))
    assert len(s.lanes) == 2 and s.meta["map_file"] == f"log_map_archive_{SID}.json"


def test_real_position_as_strings_with_a_bad_value(tmp_path):
    """The review's repro: a.parquet (position_x as strings, the last one 'abc') beside the
    unmodified real scenario."""
    from conftest import real_data

    from nlcap.sources import convert

    src = next(real_data("argoverse2").glob("scenario_*.parquet"))
    tb = pq.read_table(src)
    d = tmp_path / "in"
    d.mkdir()
    shutil.copy(src, d / "b.parquet")
    x = [str(v) for v in tb.column("position_x").to_pylist()]
    pq.write_table(_set(tb, "position_x", x[:-1] + ["abc"]), d / "a.parquet")
    rep = convert(reader, d, tmp_path / "out", skip_bad=True)
    assert (rep.read, rep.converted, rep.scenes) == (2, 1, 1)
    assert rep.skipped[0]["reason"] == f"{d / 'a.parquet'}: row {tb.num_rows - 1}: " \
                                       "position_x is not a number: 'abc'"
