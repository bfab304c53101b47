import json

import numpy as np
import pytest

from nlcap.data import load_scenes
from nlcap.sources import sumo
from nlcap.sources.sumo import SimConfig, SumoError, simulate


def test_simulated_scenes_follow_the_contract(sim_dataset):
    ds = load_scenes(sim_dataset)
    assert len(ds) == 60
    info = ds.info()
    assert (info["dt"], info["n_past"], info["n_future"], info["sources"]) == (0.1, 20, 30, ["sumo"])
    kinds = json.loads((sim_dataset / "nlcap.json").read_text())["window_kinds"]
    assert sum(kinds.values()) == 60
    for s in ds:
        assert s.focal == 0 and 1 <= s.n_agents <= 4
        assert s.valid[0].all()  # the focal vehicle is observed in the whole window
        assert s.lanes, "every window has lanes around the focal vehicle"
        truth = s.meta["sumo"]
        assert len(truth["agents"]) == s.n_agents
        assert truth["window_kind"] in kinds
        assert [a["vehicle_id"] for a in truth["agents"]] == list(s.track_ids)
        assert "" not in s.track_ids
        for a in truth["agents"]:  # leader runs name real vehicles, in window order
            assert all(r[2] and 0 <= r[0] <= r[1] < s.n_steps for r in a["leader"])
        # SUMO speed and our velocity agree; consecutive positions match that speed
        sp = np.linalg.norm(s.velocity[0], axis=-1)
        step = np.linalg.norm(np.diff(s.positions[0], axis=0), axis=-1) / s.dt
        assert np.median(np.abs(step - sp[1:])) < 0.5


def test_ground_truth_is_consistent_with_motion(sim_dataset):
    ds = load_scenes(sim_dataset)
    seen = {"junctions": 0, "stops": 0}
    for s in ds:
        for i, a in enumerate(s.meta["sumo"]["agents"]):
            sp = np.linalg.norm(s.velocity[i], axis=-1)
            for a0, a1 in a["stops"]:
                seen["stops"] += 1
                assert sp[a0: a1 + 1].max() < 0.1 + 1e-3
            for j0, j1, d, _jid in a["junctions"]:
                seen["junctions"] += 1
                assert d in ("straight", "left", "right", "uturn") and j0 <= j1
            for t, side in a["lane_changes"]:
                assert 0 <= t < s.n_steps and side in ("left", "right")
    assert seen["junctions"] > 0 and seen["stops"] > 0


def test_junction_lanes_carry_turn_direction(sim_dataset):
    s = load_scenes(sim_dataset)[0]
    internal = [ln for ln in s.lanes if ln.is_intersection]
    normal = [ln for ln in s.lanes if not ln.is_intersection]
    assert internal and normal
    assert {ln.turn_direction for ln in internal} <= {"straight", "left", "right", "uturn"}
    assert all(ln.turn_direction == "none" for ln in normal)
    assert any(ln.successors for ln in normal)


def test_same_seed_same_scenes_any_workers(tmp_path):
    cfg = dict(scenes=25, seed=11, windows_per_chunk=10, sim_seconds=80)
    a = [s.fingerprint() for s in simulate(SimConfig(**cfg, workers=1))]
    b = [s.fingerprint() for s in simulate(SimConfig(**cfg, workers=2))]
    c = [s.fingerprint() for s in simulate(SimConfig(**{**cfg, "seed": 12}))]
    assert a == b
    assert a != c


def test_config_validation():
    with pytest.raises(ValueError, match="scenes must be positive"):
        SimConfig(scenes=0).validate()
    with pytest.raises(ValueError, match="seed"):
        SimConfig(seed=-1).validate()
    with pytest.raises(ValueError, match="unknown net kinds"):
        SimConfig(net_kinds=("moon",)).validate()


def test_failing_tool_names_tool_and_output(tmp_path, monkeypatch):
    monkeypatch.setattr(sumo, "_net_args", lambda kind, rng: (["--no-such-option"], "priority"))
    with pytest.raises(SumoError, match=r"netgenerate failed \(exit \d+\): .*no-such-option"):
        next(simulate(SimConfig(scenes=1, seed=0)))


def test_missing_sumo(monkeypatch):
    monkeypatch.setattr(sumo, "sumo_home", lambda: __import__("pathlib").Path("/nonexistent"))
    monkeypatch.setattr(sumo.shutil, "which", lambda name: None)
    with pytest.raises(SumoError, match="netgenerate.*not found"):
        next(simulate(SimConfig(scenes=1)))


def test_stratified_choice_respects_shares():
    rng = np.random.default_rng(0)
    cands = [(i, 0, "trivial") for i in range(100)] + [(i, 1, "junction") for i in range(5)]
    out = sumo._stratified(cands, SimConfig(windows_per_chunk=20), rng)
    kinds = [k for _, _, k in out]
    assert len(out) == 20 and kinds.count("junction") == 5  # short kind: all of it


NET_WITH_WAITING_POINT = """<net>
  <edge id="in" from="A" to="J"><lane id="in_0" index="0" shape="0,0 10,0"/></edge>
  <edge id="out" from="J" to="B"><lane id="out_0" index="0" shape="12,2 12,10"/></edge>
  <edge id="foe" from="C" to="J"><lane id="foe_0" index="0" shape="24,0 14,0"/></edge>
  <edge id=":J_0" function="internal"><lane id=":J_0_0" index="0" shape="10,0 11,0.5"/></edge>
  <edge id=":J_3" function="internal"><lane id=":J_3_0" index="0" shape="11,0.5 12,2"/></edge>
  <edge id=":J_1" function="internal"><lane id=":J_1_0" index="0" shape="14,0 10,0.2"/></edge>
  <junction id="J" type="priority" incLanes="in_0 foe_0" intLanes=":J_0_0 :J_1_0">
    <request index="0" response="10" foes="10"/>
    <request index="1" response="00" foes="01"/>
  </junction>
  <junction id=":J_3_0" type="internal" incLanes=":J_0_0 foe_0" intLanes=":J_1_0"/>
  <connection from="in" to="out" fromLane="0" toLane="0" via=":J_0_0" dir="l"/>
  <connection from=":J_0" to="out" fromLane="0" toLane="0" via=":J_3_0" dir="l"/>
</net>
"""


def test_read_net_records_the_foes_of_an_internal_waiting_point(tmp_path):
    """A left turn's first internal lane waits at the internal junction for the foe
    internal lanes listed there (SUMO: "waiting within the intersection")."""
    path = tmp_path / "net.xml"
    path.write_text(NET_WITH_WAITING_POINT)
    net = sumo.read_net(path)
    assert net.wait_foes == {":J_0_0": {":J_1_0"}}
    assert (0, 1) in net.must_yield["J"] and (1, 0) not in net.must_yield["J"]


def test_a_lane_split_node_is_no_junction(tmp_path):
    """netgenerate's --turn-lanes adds a node where the turn lane begins, 40 m before the
    junction; its internal lanes were junction lanes, so passing it was recorded as going
    straight over a junction (94 of 216 arterial junction windows) and captioned "crosses
    the intersection" mid-block. A node with one incoming edge and straight links only is
    a pass-through: its lanes are no intersection, and real junctions keep theirs."""
    import xml.etree.ElementTree as ET

    rng = np.random.default_rng(0)
    args, _ = sumo._net_args("arterial", rng)
    sumo._run([sumo._tool("netgenerate"), *args, "--seed", "1", "-o", "n.net.xml"], tmp_path)
    net = sumo.read_net(tmp_path / "n.net.xml")
    assert net.through  # the arterial has turn lanes, hence split nodes
    lanes = {ln.id: ln for ln in net.lanes}
    root = ET.parse(tmp_path / "n.net.xml").getroot()
    edges = {ln.get("id"): e.get("id") for e in root.iter("edge") for ln in e.iter("lane")}
    n_real = 0
    for j in root.iter("junction"):
        if j.get("type") == "internal":
            continue
        inc = {edges[x] for x in (j.get("incLanes") or "").split() if x in edges}
        for lid in (j.get("intLanes") or "").split():
            if lid not in lanes:
                continue
            assert lanes[lid].is_intersection == (len(inc) > 1), (j.get("id"), lid)
            n_real += len(inc) > 1
    assert n_real > 0


def test_standing_still_all_window_is_trivial():
    """A vehicle stopped from before the window to after it (parked, or at a red light all
    5 s) was a "stop" window: 130 of 231 kept stop windows; the labeller calls them static."""
    from types import SimpleNamespace

    cfg = sumo.SimConfig(scenes=1)
    t0 = 100 + cfg.n_past - 1
    end = 100 + cfg.n_past + cfg.n_future - 1
    ch = SimpleNamespace(speed=np.zeros((1, 400)))
    ev = lambda stops: SimpleNamespace(junctions=[[]], lane_changes=[[]], stops=[stops])  # noqa: E731
    assert sumo.classify(ch, ev([(50, 300)]), 0, 100, cfg) == "trivial"  # still throughout
    assert sumo.classify(ch, ev([(t0 + 5, 300)]), 0, 100, cfg) == "stop"  # stops ahead
    assert sumo.classify(ch, ev([(50, end - 10)]), 0, 100, cfg) == "stop"  # pulls away ahead
    assert sumo.classify(ch, ev([(50, t0 - 1)]), 0, 100, cfg) == "trivial"  # stop in the past
