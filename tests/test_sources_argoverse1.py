"""Argoverse 1.1 reader: the real sample sequences and broken CSVs."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from nlcap.cli import main
from nlcap.data import load_scenes, write_scenes
from nlcap.sources import get_reader
from nlcap.sources.argoverse1 import parse_vector_map
from nlcap.sources.common import BadInput

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
AV1 = REAL / "argoverse1"
needs_real = pytest.mark.skipif(not AV1.is_dir(), reason=f"real samples absent ({AV1})")
reader = get_reader("argoverse1")
HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n"


def _seq(n_steps=50, others=1, city="PIT"):
    rows = []
    for k in range(n_steps):
        t = 100.0 + 0.1 * k
        rows.append(f"{t},agent,AGENT,{1.0 * k},{2.0},{city}")
        rows.append(f"{t},av,AV,{0.5 * k},{-3.0},{city}")
        for o in range(others):
            if k % 2 == 0:
                rows.append(f"{t},o{o},OTHERS,{10.0 + o},{0.2 * k},{city}")
    return rows


def _write(path: Path, rows, header=HEADER):
    path.write_text(header + "\n".join(rows) + "\n")
    return path


@needs_real
def test_real_sequences_match_csv():
    results = list(reader.results(AV1))
    assert len(results) == 20
    # 6 of the 20 sample sequences step 0.118-0.281 s (median), not 0.1 s: bad input, named
    off = {r.item: r.error for r in results if r.skipped}
    assert sorted(off) == ["10.csv", "12.csv", "14.csv", "16.csv", "19.csv", "20.csv"]
    assert all(r.bad for r in results if r.skipped)
    assert "0.281 s apart (median)" in off["10.csv"] and "span 13.1 s" in off["10.csv"]
    kept = list(reader.results(AV1, step_tolerance=float("inf")))
    assert all(not r.skipped for r in kept)
    for r in kept:
        (s,) = r.scenes
        assert (s.n_steps, s.n_past, s.source) == (50, 20, "argoverse1")
        assert s.focal == 0 and s.valid[0].all()  # the AGENT track, all 50 steps
        with open(AV1 / r.item, newline="") as f:
            rows = list(csv.DictReader(f))
        agent = sorted((float(x["TIMESTAMP"]), float(x["X"]), float(x["Y"]))
                       for x in rows if x["OBJECT_TYPE"] == "AGENT")
        np.testing.assert_array_equal(s.positions[0],
                                      np.array([a[1:] for a in agent], np.float32))
        assert s.track_ids[0] == next(x["TRACK_ID"] for x in rows if x["OBJECT_TYPE"] == "AGENT")
        assert s.n_agents == len({x["TRACK_ID"] for x in rows})
        assert s.valid.sum() == len(rows)
        assert s.meta["city"] == rows[0]["CITY_NAME"]
        assert s.lanes == ()
        # every observed position of every track, at its own timestamp
        times = sorted({float(x["TIMESTAMP"]) for x in rows})
        x = rows[len(rows) // 2]
        a, t = s.track_ids.index(x["TRACK_ID"]), times.index(float(x["TIMESTAMP"]))
        assert s.valid[a, t]
        np.testing.assert_array_equal(s.positions[a, t], np.float32([x["X"], x["Y"]]))


@needs_real
def test_real_round_trip(tmp_path):
    scenes = list(reader.scenes(AV1, step_tolerance=float("inf")))
    write_scenes(scenes, tmp_path / "ds")
    back = list(load_scenes(tmp_path / "ds"))
    assert [s.fingerprint() for s in back] == [s.fingerprint() for s in scenes]


def test_synthetic_sequence_types_order_velocity(tmp_path):
    f = _write(tmp_path / "7.csv", _seq())
    (s,) = list(reader.scenes(f))
    assert s.scenario_id == "7" and s.track_ids == ("agent", "av", "o0")
    assert s.agent_types == ("vehicle", "vehicle", "unknown")
    np.testing.assert_allclose(s.velocity[0, 1:], np.tile([10.0, 0.0], (49, 1)), rtol=1e-4)
    assert s.valid[2].sum() == 25 and s.meta["focal_candidates"] == [0]


@pytest.mark.parametrize("mutate, match", [
    (lambda r: [x.replace(",OTHERS,", ",ALIEN,") for x in r], r"line \d+: unknown OBJECT_TYPE 'ALIEN'"),
    (lambda r: r[:5] + ["100.5,agent,AGENT,nan,2.0,PIT"] + r[5:], r"line 7: X is empty or NaN"),
    (lambda r: r[:3] + ["100.5,agent,AGENT,inf,2.0,PIT"] + r[3:], r"line 5: X/Y not finite"),
    (lambda r: r[:4] + ["100.5,agent,AGENT,1.0"] + r[4:], r"line 6: expected 6 columns, got 4"),
    (lambda r: r[:2] + ["100.5,agent,AGENT,abc,1.0,PIT"] + r[2:], r"line 4: X is not a number"),
    (lambda r: [x.replace(",AGENT,", ",OTHERS,") for x in r], r"0 AGENT tracks"),
    (lambda r: r + [r[0]], r"second row for track agent"),
])
def test_bad_rows(tmp_path, mutate, match):
    f = _write(tmp_path / "1.csv", mutate(_seq()))
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(f))
    assert str(e.value).startswith(str(f))


def test_missing_column_and_empty(tmp_path):
    rows = [",".join(x.split(",")[:4] + x.split(",")[5:]) for x in _seq()]
    f = _write(tmp_path / "m.csv", rows, header="TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,CITY_NAME\n")
    with pytest.raises(BadInput, match="missing column.*Y"):
        list(reader.scenes(f))
    (tmp_path / "e.csv").write_text("")
    with pytest.raises(BadInput, match="e.csv: empty file"):
        list(reader.scenes(tmp_path / "e.csv"))
    (tmp_path / "h.csv").write_text(HEADER)
    with pytest.raises(BadInput, match="h.csv: no data rows"):
        list(reader.scenes(tmp_path / "h.csv"))


def test_short_sequence_is_unusable_not_bad(tmp_path):
    _write(tmp_path / "short.csv", _seq(n_steps=10))
    (r,) = list(reader.results(tmp_path))
    assert r.skipped and not r.bad and "window needs past 20" in r.error


def test_cli_error_and_skip_bad(tmp_path, capsys):
    d = tmp_path / "in"
    d.mkdir()
    _write(d / "1.csv", _seq())
    _write(d / "2.csv", [x.replace(",OTHERS,", ",ALIEN,") for x in _seq()])
    rc = main(["convert", "--source", "argoverse1", str(d), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "2.csv: line" in err and "ALIEN" in err
    rc = main(["convert", "--source", "argoverse1", str(d), "--out", str(tmp_path / "o"),
               "--skip-bad", "--report", str(tmp_path / "r.csv")])
    out = capsys.readouterr().out
    assert rc == 0 and "read 2 sequences: 1 converted, 1 skipped (1 bad" in out
    assert "no lanes" in out
    rows = list(csv.DictReader(open(tmp_path / "r.csv")))
    assert len(rows) == 1 and rows[0]["item"] == "2.csv" and "ALIEN" in rows[0]["reason"]
    assert len(load_scenes(tmp_path / "o")) == 1


MAP_XML = """<?xml version="1.0"?>
<ArgoverseVectorMap>
 <node id="0" x="0.0" y="0.0" /><node id="1" x="10.0" y="0.0" /><node id="2" x="20.0" y="0.0" />
 <node id="3" x="20.0" y="10.0" /><node id="4" x="500.0" y="500.0" /><node id="5" x="510.0" y="500.0" />
 <way lane_id="11">
  <tag k="has_traffic_control" v="False" /><tag k="turn_direction" v="NONE" />
  <tag k="is_intersection" v="False" /><tag k="l_neighbor_id" v="None" />
  <tag k="r_neighbor_id" v="13" /><nd ref="0" /><nd ref="1" /><tag k="successor" v="12" />
 </way>
 <way lane_id="12">
  <tag k="has_traffic_control" v="True" /><tag k="turn_direction" v="LEFT" />
  <tag k="is_intersection" v="True" /><tag k="l_neighbor_id" v="None" />
  <tag k="r_neighbor_id" v="None" /><nd ref="1" /><nd ref="2" /><nd ref="3" />
  <tag k="predecessor" v="11" />
 </way>
 <way lane_id="13">
  <tag k="turn_direction" v="NONE" /><tag k="is_intersection" v="False" />
  <tag k="l_neighbor_id" v="None" /><tag k="r_neighbor_id" v="None" /><nd ref="4" /><nd ref="5" />
 </way>
</ArgoverseVectorMap>
"""


def test_vector_map_lanes(tmp_path):
    m = tmp_path / "pruned_argoverse_PIT_10314_vector_map.xml"
    m.write_text(MAP_XML)
    lanes = {ln.id: ln for ln in parse_vector_map(m)}
    assert lanes["11"].successors == ("12",) and lanes["11"].right_neighbor == "13"
    assert lanes["12"].turn_direction == "left" and lanes["12"].is_intersection
    assert lanes["12"].predecessors == ("11",) and lanes["11"].turn_direction == "none"
    f = _write(tmp_path / "1.csv", _seq())
    (s,) = list(reader.scenes(f, map=str(m)))
    # the focal agent is at (19, 2) at t = 0: lanes 11 and 12 are near, 13 is 500 m away
    assert sorted(ln.id for ln in s.lanes) == ["11", "12"]
    (s,) = list(reader.scenes(f, map=str(m), map_radius=1.0))
    assert [ln.id for ln in s.lanes] == ["12"]
    bad = tmp_path / "mymap.xml"
    bad.write_text(MAP_XML)
    with pytest.raises(BadInput, match="cannot tell the city"):
        list(reader.results(f, map=str(bad)))


# ------------------------------------------------------------ review fixes (readers)
def test_lanes_are_chosen_at_each_windows_t0(tmp_path):
    """Lanes were chosen around the AGENT at log step 19 whatever the window: with --past 10
    by a future position, and the same lanes for every --stride window."""
    from nlcap.sources.common import Window

    nodes, ways = [], []
    for k in (9, 19, 39, 49):  # a 2 m lane under the AGENT at (k, 2) at step k
        nodes += [f'<node id="{k}a" x="{k - 1.0}" y="2.0" />',
                  f'<node id="{k}b" x="{k + 1.0}" y="2.0" />']
        ways.append(f'<way lane_id="L{k}"><nd ref="{k}a" /><nd ref="{k}b" /></way>')
    m = tmp_path / "pruned_argoverse_PIT_1_vector_map.xml"
    m.write_text("<ArgoverseVectorMap>" + "".join(nodes + ways) + "</ArgoverseVectorMap>")
    f = _write(tmp_path / "1.csv", _seq())

    def lanes(w):
        return [(s.meta.get("window_start", 0) + s.n_past - 1, [ln.id for ln in s.lanes])
                for s in reader.scenes(f, w, map=str(m), map_radius=3.0)]

    assert lanes(Window()) == [(19, ["L19"])]
    assert lanes(Window(past=10, future=30)) == [(9, ["L9"])]
    assert lanes(Window(past=10, future=10, stride=10)) == \
        [(9, ["L9"]), (19, ["L19"]), (29, []), (39, ["L39"])]
    assert lanes(Window(past=50, future=0)) == [(49, ["L49"])]


@pytest.mark.parametrize("data, match", [
    # one Latin-1 byte (0xe9) in CITY_NAME on file line 4
    (lambda rows: (HEADER + "\n".join(rows[:2]) + "\n").encode()
     + b"100.1,o9,OTHERS,1.0,2.0,P\xe9T\n" + ("\n".join(rows[2:]) + "\n").encode(),
     r"line 4: not UTF-8 text \(byte 0xe9\)"),
    # binary content: 0x0a and 0x0d before the first byte that is not UTF-8 (0x80)
    (lambda rows: bytes(range(256)) * 4, r"line 3: not UTF-8 text \(byte 0x80\)"),
])
def test_non_utf8_csv_is_bad_input(tmp_path, data, match):
    """pyarrow refused the file and the line locator then raised UnicodeDecodeError."""
    f = tmp_path / "1.csv"
    f.write_bytes(data(_seq()))
    with pytest.raises(BadInput, match=match) as e:
        list(reader.scenes(f))
    assert str(e.value).startswith(str(f))
    from nlcap.sources import convert

    _write(tmp_path / "2.csv", _seq())
    rep = convert(reader, tmp_path, tmp_path / "out", skip_bad=True)
    assert (rep.read, rep.converted, rep.skipped[0]["kind"]) == (2, 1, "bad")


@pytest.mark.parametrize("mutate, match", [
    # header, 5 rows, two blank lines, 6 rows: a non-number X on file line 15
    (lambda r: r[:5] + ["", ""] + r[5:11] + ["100.5,agent,AGENT,abc,2.0,PIT"] + r[11:],
     r"line 15: X is not a number: 'abc'"),
    # header, 3 rows, two blank lines, 17 rows: NaN X on file line 24
    (lambda r: r[:3] + ["", ""] + r[3:20] + ["100.5,agent,AGENT,nan,2.0,PIT"] + r[20:],
     r"line 24: X is empty or NaN"),
    (lambda r: ["", ""] + r[:3] + [""] + r[3:9] + ["100.5,agent,AGENT,inf,2.0,PIT"] + r[9:],
     r"line 14: X/Y not finite"),
    (lambda r: r[:2] + [""] + r[2:6] + ["100.5,agent,AGENT,1.0"] + r[6:],
     r"line 9: expected 6 columns, got 4"),
    (lambda r: r[:4] + ["", "", ""] + r[4:] + [r[0]],
     rf"line {len(_seq()) + 5}: second row for track agent at TIMESTAMP 100\.0$"),
    (lambda r: [""] + r[:2] + [""] + [r[2].replace(",OTHERS,", ",ALIEN,")] + r[3:],
     r"line 6: unknown OBJECT_TYPE 'ALIEN'"),
    # an empty id, type or city; a second city (row 0 chose the map's city before)
    (lambda r: r[:4] + [r[4].replace(",av,", ",,")] + r[5:], r"line 6: TRACK_ID is empty"),
    (lambda r: r[:4] + [r[4].replace(",AV,", ",,")] + r[5:], r"line 6: OBJECT_TYPE is empty"),
    (lambda r: r[:4] + [r[4].replace(",PIT", ",")] + r[5:], r"line 6: CITY_NAME is empty"),
    (lambda r: r[:4] + [r[4].replace(",PIT", ",MIA")] + r[5:],
     r"line 6: CITY_NAME 'MIA' after 'PIT'"),
])
def test_line_numbers_count_blank_lines(tmp_path, mutate, match):
    """pyarrow skips blank lines: the messages said row index + 2, and the locator counted
    a blank line as a row of 0 columns ("line 7: expected 6 columns, got 0")."""
    f = tmp_path / "1.csv"
    f.write_text(HEADER + "\n".join(mutate(_seq())) + "\n")
    with pytest.raises(BadInput, match=match):
        list(reader.scenes(f))


def test_blank_lines_alone_are_harmless(tmp_path):
    rows = _seq()
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _write(tmp_path / "a" / "1.csv", rows)
    _write(tmp_path / "b" / "1.csv", rows[:5] + ["", ""] + rows[5:] + [""])
    (want,) = list(reader.scenes(tmp_path / "a"))
    (got,) = list(reader.scenes(tmp_path / "b"))
    assert got.fingerprint() == want.fingerprint()


def test_real_sequences_with_a_synthetic_map_default_window(tmp_path):
    """Default settings: the lanes of each real sequence are still those within the radius of
    the AGENT at log step 19 (what the reader gave before lanes were chosen per window)."""
    from conftest import real_data

    from nlcap.sources.argoverse1 import CityLanes, load_maps

    av1 = real_data("argoverse1")
    plain = list(reader.scenes(av1, step_tolerance=float("inf")))
    nodes, ways = [], []
    for n, s in enumerate(plain):
        for k in (0, 9, 19, 30, 49):
            x, y = (float(v) for v in s.positions[0, k])
            nodes += [f'<node id="{n}_{k}a" x="{x + 1.0}" y="{y + 1.0}" />',
                      f'<node id="{n}_{k}b" x="{x + 6.0}" y="{y + 3.0}" />']
            ways.append(f'<way lane_id="{n}_{k}"><nd ref="{n}_{k}a" /><nd ref="{n}_{k}b" /></way>')
    text = "<ArgoverseVectorMap>" + "".join(nodes + ways) + "</ArgoverseVectorMap>"
    mp = tmp_path / "maps"
    mp.mkdir()
    for city in ("PIT", "MIA"):
        (mp / f"pruned_argoverse_{city}_1_vector_map.xml").write_text(text)
    maps = load_maps(str(mp))
    for s in reader.scenes(av1, map=str(mp), map_radius=3.0,
                             step_tolerance=float("inf")):
        city: CityLanes = maps[s.meta["city"]]
        want = city.near(np.asarray(s.positions[0, 19], np.float64), 3.0)
        assert s.lanes == want and any(ln.id.endswith("_19") for ln in s.lanes)


def test_a_sequence_off_ten_hertz_is_bad_input(tmp_path):
    """Its scene would say dt = 0.1 s while its steps are 0.25 s apart: speed words and the
    "3 s" horizon would be wrong. --step-tolerance inf keeps it."""
    rows = [r.split(",", 1) for r in _seq()]
    slow = [f"{100.0 + 2.5 * (float(t) - 100.0):.3f},{rest}" for t, rest in rows]
    f = _write(tmp_path / "1.csv", slow)
    with pytest.raises(BadInput, match=r"timestamps 0\.250 s apart \(median\).*span 12\.2 s"):
        list(reader.scenes(f))
    assert len(list(reader.scenes(f, step_tolerance=float("inf")))) == 1
    ok = [f"{100.0 + 1.05 * (float(t) - 100.0):.3f},{rest}" for t, rest in rows]  # 5 % off
    assert len(list(reader.scenes(_write(tmp_path / "2.csv", ok)))) == 1
    from nlcap.cli import main

    rc = main(["convert", "--source", "argoverse1", str(f), "--out", str(tmp_path / "o"),
               "--step-tolerance", "inf"])
    assert rc == 0
    assert main(["convert", "--source", "womd", str(f), "--out", str(tmp_path / "p"),
                 "--step-tolerance", "1"]) == 2


def test_a_scenario_converted_twice_is_refused_or_counted(tmp_path):
    """Two files of one scenario id (the same sequence in two folders; for WOMD, validation
    and validation_interactive together) gave two scenes of one id, silently: index_of and
    every join by id then took the first."""
    from nlcap.sources import convert

    for sub in ("a", "b"):
        (tmp_path / "in" / sub).mkdir(parents=True)
        _write(tmp_path / "in" / sub / "7.csv", _seq())
    _write(tmp_path / "in" / "b" / "8.csv", _seq())
    with pytest.raises(BadInput, match=r"b/7\.csv: scenario id 7 already converted from a/7\.csv"):
        convert(reader, tmp_path / "in", tmp_path / "o")
    rep = convert(reader, tmp_path / "in", tmp_path / "o", skip_bad=True)
    s = rep.summary()
    assert (s["read"], s["converted"], s["skipped"], s["scenes"]) == (3, 2, 1, 2)
    assert rep.skipped == [{"item": "b/7.csv", "kind": "unusable",
                            "reason": "scenario id 7 already converted from a/7.csv"}]
    from nlcap.data import load_scenes

    assert sorted(sc.scenario_id for sc in load_scenes(tmp_path / "o")) == ["7", "8"]
