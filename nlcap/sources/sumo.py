"""The embedded default: scenes simulated with Eclipse SUMO.

Pipeline, one *chunk* at a time (a chunk is one simulation on one freshly generated network):

1. ``netgenerate`` builds a network of one of four kinds, chosen by the seeded RNG:
   ``grid`` (priority, traffic-light or right-before-left junctions), ``arterial``
   (a 3-lane avenue with left-turn lanes and side streets, traffic lights), ``spider`` and
   ``random``.
2. ``randomTrips.py`` draws trips (``--insertion-density``, ``--seed``) with a vehicle mix
   (cars, trucks, buses, motorcycles, bicycles; speed factors and lane-change eagerness vary).
3. ``sumo`` runs at 10 Hz with the sublane model (``--lateral-resolution``) so lane changes
   are continuous, writing floating-car data (x, y, angle, speed, lane, acceleration, leader).
4. The FCD is cut into windows of 2 s past + 3 s future (20 + 30 steps): a focal vehicle
   plus its 3 nearest neighbours at t = 0, the lanes within a radius. Windows are chosen so
   that the future is not obvious from the past: every window is classified (``junction``:
   the focal vehicle enters a junction 1-3 s after t = 0; ``lane_change``; ``stop``;
   ``speed_change``; ``trivial``: none of these), and trivial windows are kept only with
   probability ``SimConfig.keep_trivial``. The counts of each kind are reported in the
   dataset summary (``window_kinds``), never hidden.

SUMO's own record of each agent's maneuvers travels with the scene in
``scene.meta["sumo"]`` (lane changes, junction connections with their direction, stops,
leader per step, yields by the junction's right-of-way); see :func:`_window_truth`.

Memory is bounded by one chunk (``SimConfig.sim_seconds`` of traffic), not by the number of
scenes: chunks are simulated, cut and released one after the other. The same seed gives the
same scenes bit for bit, with any number of workers.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from ..scene import Lane, Scene

NET_KINDS = ("grid", "arterial", "spider", "random")
DIRS = {"s": "straight", "l": "left", "r": "right", "t": "uturn", "L": "left", "R": "right"}

# vType id -> (nlcap agent type, vClass, length m, probability, extra attributes)
VTYPES = {
    "car": ("vehicle", "passenger", 4.5, 0.70, 'speedFactor="normc(1.0,0.12,0.6,1.5)" lcSpeedGain="1.5"'),
    "truck": ("truck", "truck", 9.0, 0.08, 'speedFactor="normc(0.9,0.08,0.6,1.2)" lcSpeedGain="0.5"'),
    "bus": ("bus", "bus", 12.0, 0.05, 'speedFactor="normc(0.85,0.05,0.6,1.1)"'),
    "moto": ("motorcycle", "motorcycle", 2.2, 0.09, 'speedFactor="normc(1.1,0.15,0.6,1.6)" lcSpeedGain="3.0"'),
    "bike": ("cyclist", "bicycle", 1.6, 0.08, 'maxSpeed="6.0" speedFactor="normc(1,0.1,0.6,1.3)"'),
}


class SumoError(RuntimeError):
    """SUMO missing or failing; the message names the tool and what it printed."""


@dataclass
class SimConfig:
    """Settings of the simulated benchmark (all times in seconds, distances in metres)."""

    scenes: int = 1000
    seed: int = 0
    sim_seconds: float = 150.0  # length of one chunk's simulation
    warmup: float = 30.0  # no window starts before this
    n_past: int = 20
    n_future: int = 30
    stride: int = 5  # steps between candidate window starts of one vehicle
    max_agents: int = 4
    neighbor_radius: float = 40.0
    lane_radius: float = 60.0
    keep_trivial: float = 0.2  # probability of keeping a trivial window
    windows_per_chunk: int = 120
    lateral_resolution: float = 0.8
    workers: int = 1
    net_kinds: tuple[str, ...] = NET_KINDS

    def validate(self) -> None:
        if self.scenes <= 0:
            raise ValueError(f"scenes must be positive, got {self.scenes}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        bad = set(self.net_kinds) - set(NET_KINDS)
        if bad or not self.net_kinds:
            raise ValueError(f"unknown net kinds {sorted(bad)}; choose from {NET_KINDS}")
        if not 0 <= self.keep_trivial <= 1:
            raise ValueError(f"keep_trivial must be in [0, 1], got {self.keep_trivial}")


# ----------------------------------------------------------------------------- tools
def sumo_home() -> Path:
    env = os.environ.get("SUMO_HOME")
    if env and Path(env).is_dir():
        return Path(env)
    try:
        import sumo  # the eclipse-sumo wheel

        return Path(sumo.SUMO_HOME)
    except ImportError:
        raise SumoError("SUMO not found: install it with `pip install eclipse-sumo` "
                        "or set SUMO_HOME") from None


def _tool(name: str) -> str:
    p = sumo_home() / "bin" / name
    if p.exists():
        return str(p)
    w = shutil.which(name)
    if w:
        return w
    raise SumoError(f"SUMO tool {name!r} not found in {sumo_home() / 'bin'} or on PATH")


def _run(cmd: list[str], cwd: Path) -> None:
    tool = Path(cmd[1] if cmd[0] == sys.executable else cmd[0]).name
    try:
        r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)
    except FileNotFoundError as e:
        raise SumoError(f"{tool}: cannot run ({e})") from None
    except subprocess.TimeoutExpired:
        raise SumoError(f"{tool}: timed out after 600 s") from None
    if r.returncode != 0:
        said = (r.stderr.strip() or r.stdout.strip()).splitlines()[-5:]
        raise SumoError(f"{tool} failed (exit {r.returncode}): " + " | ".join(said))


def chunk_seed(seed: int, chunk: int) -> int:
    h = hashlib.sha256(f"nlcap-sumo-{seed}-{chunk}".encode()).digest()
    return int.from_bytes(h[:4], "little") % (2**31 - 1)


# ----------------------------------------------------------------------------- networks
def _net_args(kind: str, rng: np.random.Generator) -> tuple[list[str], str]:
    common = ["--no-turnarounds", "true", "--junctions.corner-detail", "5",
              "--default.speed", f"{rng.choice([11.1, 13.9, 16.7]):.1f}"]
    if kind == "grid":
        jt = str(rng.choice(["priority", "traffic_light", "right_before_left"]))
        lanes = 1 if jt == "right_before_left" else int(rng.integers(1, 3))
        args = ["--grid", "--grid.number", str(int(rng.integers(3, 5))),
                "--grid.length", f"{rng.uniform(90, 170):.0f}",
                "--grid.attach-length", "80", "-L", str(lanes),
                "--default-junction-type", jt]
        if lanes == 2 and rng.random() < 0.5:
            args += ["--turn-lanes", "1", "--turn-lanes.length", "30"]
        return args + common, jt
    if kind == "arterial":
        args = ["--grid", "--grid.x-number", str(int(rng.integers(4, 6))), "--grid.y-number", "1",
                "--grid.x-length", f"{rng.uniform(150, 250):.0f}", "--grid.attach-length", "120",
                "-L", str(int(rng.integers(2, 4))), "--turn-lanes", "1",
                "--turn-lanes.length", "40", "--default-junction-type", "traffic_light"]
        return args + common, "traffic_light"
    if kind == "spider":
        jt = str(rng.choice(["priority", "traffic_light"]))
        args = ["--spider", "--spider.arm-number", str(int(rng.integers(4, 7))),
                "--spider.circle-number", "3", "--spider.space-radius", f"{rng.uniform(70, 110):.0f}",
                "-L", str(int(rng.integers(1, 3))), "--default-junction-type", jt]
        return args + common, jt
    if kind == "random":
        jt = str(rng.choice(["priority", "right_before_left"]))
        args = ["--rand", "--rand.iterations", "60", "--rand.min-distance", "80",
                "--rand.max-distance", "180", "-L", str(int(rng.integers(1, 3))),
                "--default-junction-type", jt]
        return args + common, jt
    raise ValueError(f"unknown net kind {kind!r}")


@dataclass
class NetInfo:
    """What the window cutter needs from a ``.net.xml``."""

    lanes: list[Lane]
    lane_index: dict[str, int]
    lane_edge: dict[str, str]  # lane id -> edge id (normal lanes)
    lane_num: dict[str, int]  # lane id -> index on its edge (normal lanes)
    internal: dict[str, tuple[str, str, int]]  # internal lane -> (junction, dir, link index)
    must_yield: dict[str, set[tuple[int, int]]]  # junction -> {(i, j): link i yields to j}
    seg_a: np.ndarray = field(repr=False)  # [K, 2] start of every lane segment
    seg_b: np.ndarray = field(repr=False)  # [K, 2] its end
    seg_lane: np.ndarray = field(repr=False)  # [K] lane index of each segment
    # first part of a split internal lane (a left turn's internal waiting point) -> the foe
    # internal lanes of that internal junction (its intLanes)
    wait_foes: dict[str, set[str]] = field(default_factory=dict, repr=False)
    # internal lanes of pass-through nodes (one incoming edge, straight on only: where
    # netgenerate adds a turn lane 40 m before a junction): no intersection, no passage
    through: set[str] = field(default_factory=set, repr=False)

    def lanes_near(self, p: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the lanes with a segment within ``radius`` of point ``p``."""
        d = self.seg_b - self.seg_a
        ll = np.maximum((d * d).sum(-1), 1e-12)
        u = np.clip(((p - self.seg_a) * d).sum(-1) / ll, 0.0, 1.0)
        q = self.seg_a + u[:, None] * d
        return np.unique(self.seg_lane[np.hypot(q[:, 0] - p[0], q[:, 1] - p[1]) <= radius])


def read_net(path: Path) -> NetInfo:
    root = ET.parse(path).getroot()
    shapes: dict[str, np.ndarray] = {}
    edge_of: dict[str, str] = {}
    num_of: dict[str, int] = {}
    edge_lanes: dict[str, list[str]] = {}
    internal_lanes: set[str] = set()
    for e in root.iter("edge"):
        internal = e.get("function") == "internal"
        for ln in e.iter("lane"):
            lid = ln.get("id")
            pts = np.array([[float(v) for v in p.split(",")[:2]] for p in ln.get("shape").split()],
                           np.float32)
            if len(pts) < 2:
                continue
            shapes[lid] = pts
            if internal:
                internal_lanes.add(lid)
            else:
                edge_of[lid] = e.get("id")
                num_of[lid] = int(ln.get("index"))
                edge_lanes.setdefault(e.get("id"), []).append(lid)
    succ: dict[str, set[str]] = {k: set() for k in shapes}
    pred: dict[str, set[str]] = {k: set() for k in shapes}
    via_dir: dict[str, str] = {}
    chain_next: dict[str, str] = {}
    for c in root.iter("connection"):
        a = f"{c.get('from')}_{c.get('fromLane')}"
        b = f"{c.get('to')}_{c.get('toLane')}"
        via = c.get("via")
        d = DIRS.get(c.get("dir", "s"), "straight")
        hops = [a, via, b] if via else [a, b]
        for u, v in zip(hops, hops[1:]):
            if u in succ and v in pred:
                succ[u].add(v)
                pred[v].add(u)
        if via:
            via_dir.setdefault(via, d)
            if a in internal_lanes:  # second part of a split internal lane
                chain_next[a] = via
    # internal lanes -> (junction, dir, link index); link index = position in intLanes
    internal: dict[str, tuple[str, str, int]] = {}
    must_yield: dict[str, set[tuple[int, int]]] = {}
    wait_foes: dict[str, set[str]] = {}
    through: set[str] = set()
    for j in root.iter("junction"):
        if j.get("type") == "internal":  # internal junctions (waiting points inside a junction)
            # incLanes: the internal lane that waits here first, then foe incoming lanes;
            # intLanes: the foe internal lanes it waits for
            inc = (j.get("incLanes") or "").split()
            if inc and inc[0].startswith(":"):
                wait_foes[inc[0]] = set((j.get("intLanes") or "").split())
            continue
        jid = j.get("id")
        ints = (j.get("intLanes") or "").split()
        for k, lid in enumerate(ints):
            internal[lid] = (jid, via_dir.get(lid, "straight"), k)
        inc_edges = {edge_of[x] for x in (j.get("incLanes") or "").split() if x in edge_of}
        if len(inc_edges) == 1 and ints and all(via_dir.get(x, "straight") == "straight"
                                                for x in ints):
            through.update(ints)
        pairs = set()
        for r in j.iter("request"):
            i = int(r.get("index"))
            resp = r.get("response", "")
            for jj, bit in enumerate(reversed(resp)):
                if bit == "1" and jj != i:
                    pairs.add((i, jj))
        must_yield[jid] = pairs
    # second parts inherit the junction and link of the first part (and vice versa)
    for first, second in chain_next.items():
        if first in internal and second not in internal:
            internal[second] = internal[first]
        elif second in internal and first not in internal:
            internal[first] = internal[second]
    for lid in internal_lanes:
        if lid not in internal:
            jid = lid[1:].rsplit("_", 2)[0]
            internal[lid] = (jid, via_dir.get(lid, "straight"), -1)
    lanes: list[Lane] = []
    index: dict[str, int] = {}
    # a split internal lane's parts are of one node
    for first, second in chain_next.items():
        if first in through or second in through:
            through.update((first, second))
    for lid, pts in shapes.items():
        is_int = lid in internal_lanes and lid not in through
        left = right = None
        if lid in edge_of:
            k = num_of[lid]
            sib = {num_of[x]: x for x in edge_lanes[edge_of[lid]]}
            left, right = sib.get(k + 1), sib.get(k - 1)
        index[lid] = len(lanes)
        lanes.append(Lane(
            id=lid, centerline=pts, is_intersection=is_int,
            turn_direction=internal[lid][1] if is_int else "none",
            predecessors=tuple(sorted(pred[lid])), successors=tuple(sorted(succ[lid])),
            left_neighbor=left, right_neighbor=right,
        ))
    if lanes:
        seg_a = np.concatenate([ln.centerline[:-1] for ln in lanes]).astype(np.float64)
        seg_b = np.concatenate([ln.centerline[1:] for ln in lanes]).astype(np.float64)
        seg_lane = np.concatenate([np.full(len(ln.centerline) - 1, k) for k, ln in enumerate(lanes)])
    else:
        seg_a = seg_b = np.zeros((0, 2))
        seg_lane = np.zeros(0, np.int64)
    return NetInfo(lanes, index, edge_of, num_of, internal, must_yield, seg_a, seg_b, seg_lane,
                   wait_foes=wait_foes, through=through)


# ----------------------------------------------------------------------------- simulation
def _vtypes_xml() -> str:
    rows = []
    for vid, (_, vclass, length, prob, extra) in VTYPES.items():
        rows.append(
            f'    <vType id="{vid}" vClass="{vclass}" length="{length}" probability="{prob}" '
            f'lcStrategic="1.0" lcCooperative="0.8" '
            f'latAlignment="center" {extra}/>')
    return ("<additional>\n  <vTypeDistribution id=\"mix\">\n" + "\n".join(rows)
            + "\n  </vTypeDistribution>\n</additional>\n")


@dataclass
class Chunk:
    """One simulation, laid out as dense [V, S] arrays (S steps of 0.1 s)."""

    kind: str
    junction_type: str
    seed: int
    net: NetInfo
    vehicles: list[str]
    vtype: list[str]
    x: np.ndarray
    y: np.ndarray
    angle: np.ndarray
    speed: np.ndarray
    lane: np.ndarray  # lane index into net.lanes, -1 where absent
    leader: np.ndarray  # vehicle index of the leader, -1 where none
    valid: np.ndarray


def simulate_chunk(cfg: SimConfig, chunk: int, workdir: Path) -> Chunk:
    """Generate a network, trips and one SUMO run; return the FCD as dense arrays."""
    cs = chunk_seed(cfg.seed, chunk)
    rng = np.random.default_rng(cs)
    kind = str(rng.choice(list(cfg.net_kinds)))
    d = workdir / f"chunk{chunk:05d}"
    d.mkdir(parents=True, exist_ok=True)
    net_args, jt = _net_args(kind, rng)
    _run([_tool("netgenerate"), *net_args, "--seed", str(cs), "-o", "net.net.xml"], d)
    (d / "vtypes.add.xml").write_text(_vtypes_xml())
    density = rng.uniform(120, 260)
    trips = sumo_home() / "tools" / "randomTrips.py"
    if not trips.exists():
        raise SumoError(f"randomTrips.py not found at {trips}")
    _run([sys.executable, str(trips), "-n", "net.net.xml", "-o", "trips.xml",
          "-b", "0", "-e", f"{cfg.sim_seconds - 5:.0f}", "--insertion-density", f"{density:.1f}",
          "--seed", str(cs), "--fringe-factor", "5", "--min-distance", "150",
          "--random-depart", "--trip-attributes", 'type="mix" departLane="best" departSpeed="max"',
          "--additional-files", "vtypes.add.xml", "--validate"], d)
    _run([_tool("sumo"), "-n", "net.net.xml", "-r", "trips.xml", "-a", "vtypes.add.xml",
          "--step-length", "0.1", "--lateral-resolution", f"{cfg.lateral_resolution}",
          "--begin", "0", "--end", f"{cfg.sim_seconds:.0f}", "--seed", str(cs),
          "--fcd-output", "fcd.csv", "--fcd-output.acceleration",
          "--fcd-output.max-leader-distance", "50",
          "--no-step-log", "--duration-log.disable", "--no-warnings",
          "--time-to-teleport", "120", "--collision.action", "warn", "--threads", "1"], d)
    net = read_net(d / "net.net.xml")
    ch = _read_fcd(d / "fcd.csv", net, kind, jt, cs, cfg)
    shutil.rmtree(d, ignore_errors=True)
    return ch


def _read_fcd(path: Path, net: NetInfo, kind: str, jt: str, cs: int, cfg: SimConfig) -> Chunk:
    import pyarrow as pa
    import pyarrow.csv as pcsv

    cols = {"timestep_time": pa.float64(), "vehicle_id": pa.string(), "vehicle_x": pa.float64(),
            "vehicle_y": pa.float64(), "vehicle_angle": pa.float64(), "vehicle_type": pa.string(),
            "vehicle_speed": pa.float64(), "vehicle_lane": pa.string(),
            "vehicle_leaderID": pa.string()}
    t = pcsv.read_csv(path, parse_options=pcsv.ParseOptions(delimiter=";"),
                      convert_options=pcsv.ConvertOptions(column_types=cols,
                                                          include_columns=list(cols),
                                                          strings_can_be_null=False))
    import pyarrow.compute as pc

    # steps with no vehicle on the network appear as rows with an empty vehicle id
    t = t.filter(pc.not_equal(t["vehicle_id"], ""))
    n_steps = int(round(cfg.sim_seconds / 0.1)) + 1
    if t.num_rows == 0:
        raise SumoError(f"sumo wrote no vehicles to {path} (network kind {kind})")
    step = np.rint(t["timestep_time"].to_numpy() / 0.1).astype(np.int64)
    vid = t["vehicle_id"].dictionary_encode().combine_chunks()
    vehicles = [str(v) for v in vid.dictionary.to_pylist()]
    vi = vid.indices.to_numpy()
    vt_col = t["vehicle_type"].to_numpy(zero_copy_only=False)
    vtype = [""] * len(vehicles)
    vtype_arr = np.empty(len(vehicles), object)
    vtype_arr[vi] = vt_col
    vtype = [str(v).split("#")[0] for v in vtype_arr]
    v, s = len(vehicles), n_steps
    x = np.zeros((v, s), np.float64)
    y = np.zeros((v, s), np.float64)
    ang = np.zeros((v, s), np.float64)
    spd = np.zeros((v, s), np.float32)
    lane = np.full((v, s), -1, np.int32)
    lead = np.full((v, s), -1, np.int32)
    valid = np.zeros((v, s), bool)
    ok = step < s
    vi, step = vi[ok], step[ok]
    x[vi, step] = t["vehicle_x"].to_numpy()[ok]
    y[vi, step] = t["vehicle_y"].to_numpy()[ok]
    ang[vi, step] = t["vehicle_angle"].to_numpy()[ok]
    spd[vi, step] = t["vehicle_speed"].to_numpy()[ok]
    valid[vi, step] = True
    lanes = t["vehicle_lane"].dictionary_encode().combine_chunks()
    lmap = np.array([net.lane_index.get(str(l), -1) for l in lanes.dictionary.to_pylist()]
                    + [-1], np.int32)
    lidx = lanes.indices.fill_null(len(lmap) - 1).to_numpy()
    lane[vi, step] = lmap[lidx[ok]]
    leaders = t["vehicle_leaderID"].dictionary_encode().combine_chunks()
    vpos = {name: k for k, name in enumerate(vehicles)}
    lemap = np.array([vpos.get(str(l), -1) for l in leaders.dictionary.to_pylist()] + [-1],
                     np.int32)
    lead[vi, step] = lemap[leaders.indices.fill_null(len(lemap) - 1).to_numpy()[ok]]
    # SUMO reports the front bumper; move to the vehicle's centre.
    yaw = np.deg2rad(90.0 - ang)
    half = np.array([VTYPES.get(vt, VTYPES["car"])[2] / 2 for vt in vtype])[:, None]
    x = x - half * np.cos(yaw)
    y = y - half * np.sin(yaw)
    return Chunk(kind, jt, cs, net, vehicles, vtype, x, y, ang, spd, lane, lead, valid)


# ----------------------------------------------------------------------------- ground truth
@dataclass
class Events:
    """Per-vehicle maneuver events over a whole chunk (chunk steps)."""

    lane_changes: list[list[tuple[int, str]]]
    junctions: list[list[tuple[int, int, str, str, int]]]  # enter, exit, dir, junction, link
    stops: list[list[tuple[int, int]]]
    yields: list[list[tuple[int, int]]]  # (step, other vehicle index): the step it entered
    #   the junction, or for a wait at an internal waiting point the step the foe is first
    #   seen on a foe lane of it


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) runs of True."""
    if not mask.any():
        return []
    m = np.concatenate([[False], mask, [False]])
    d = np.diff(m.astype(np.int8))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist()))


def chunk_events(ch: Chunk) -> Events:
    net = ch.net
    lane_ids = [ln.id for ln in net.lanes]
    # internal lanes (no lane change is read across them) and, of those, the ones that are a
    # junction passage (not a pass-through node's)
    is_internal = np.array([ln.id.startswith(":") for ln in net.lanes] + [False])
    is_junction = np.array([ln.is_intersection for ln in net.lanes] + [False])
    V = len(ch.vehicles)
    lcs: list[list[tuple[int, str]]] = [[] for _ in range(V)]
    juns: list[list[tuple[int, int, str, str, int]]] = [[] for _ in range(V)]
    stops: list[list[tuple[int, int]]] = []
    for v in range(V):
        lane = ch.lane[v]
        ok = ch.valid[v]
        steps = np.flatnonzero(ok)
        if steps.size == 0:
            stops.append([])
            continue
        ln = lane[steps]
        change = np.flatnonzero(ln[1:] != ln[:-1]) + 1
        for c in change:
            a, b = ln[c - 1], ln[c]
            if a < 0 or b < 0 or is_internal[a] or is_internal[b]:
                continue
            la, lb = lane_ids[a], lane_ids[b]
            if net.lane_edge.get(la) == net.lane_edge.get(lb):
                d = net.lane_num[lb] - net.lane_num[la]
                if d != 0:
                    lcs[v].append((int(steps[c]), "left" if d > 0 else "right"))
        # junction passages: runs of internal lanes of real junctions
        internal = np.where(ln >= 0, is_junction[np.maximum(ln, 0)], False)
        for s0, s1 in _runs(internal):
            lid = lane_ids[ln[s0]]
            jid, d, link = net.internal[lid]
            juns[v].append((int(steps[s0]), int(steps[s1]), d, jid, link))
        stops.append([(int(steps[a]), int(steps[b]))
                      for a, b in _runs(ch.speed[v, steps] < 0.1)])
    # yields by right of way
    by_junction: dict[str, list[tuple[int, int, int]]] = {}
    for v in range(V):
        for s0, _s1, _d, jid, link in juns[v]:
            by_junction.setdefault(jid, []).append((s0, v, link))
    ylds: list[list[tuple[int, int]]] = [[] for _ in range(V)]
    for jid, passes in by_junction.items():
        pairs = net.must_yield.get(jid, set())
        if not pairs:
            continue
        passes.sort()
        for k, (s_t, v_t, l_t) in enumerate(passes):
            if l_t < 0:
                continue
            a0 = max(0, s_t - 40)
            sp = ch.speed[v_t, a0: s_t + 1][ch.valid[v_t, a0: s_t + 1]]
            if sp.size < 2:
                continue
            if not _slowed(sp):
                continue
            for s_o, v_o, l_o in passes[:k]:
                if v_o != v_t and s_t - 50 <= s_o < s_t and (l_t, l_o) in pairs:
                    ylds[v_t].append((s_t, v_o))
    # yields at internal waiting points: a left turn may enter the junction despite foes and
    # waits at the end of the first part of its split internal lane (SUMO's internal
    # junction) for vehicles on that junction's foe lanes; recorded at the step a foe is
    # first seen there while the vehicle is on the first part, if it slowed there
    for first, foes in net.wait_foes.items():
        fi = net.lane_index.get(first)
        fo = [net.lane_index[x] for x in foes if x in net.lane_index]
        if fi is None or not fo:
            continue
        on_first = ch.lane == fi
        waiting = np.flatnonzero(on_first.any(1))
        if waiting.size == 0:
            continue
        on_foe = np.isin(ch.lane, fo)
        for v_t in waiting.tolist():
            for a, b in _runs(on_first[v_t] & ch.valid[v_t]):
                sp = ch.speed[v_t, a: b + 1]
                if not _slowed(sp):
                    continue
                seen = on_foe[:, a: b + 1] & ch.valid[:, a: b + 1]
                for v_o in np.flatnonzero(seen.any(1)).tolist():
                    if v_o != v_t:
                        ylds[v_t].append((a + int(np.argmax(seen[v_o])), v_o))
    # both rules can record one wait (a left turn entering with foes already on the foe
    # lanes): each (step, foe) once
    ylds = [sorted(set(y)) for y in ylds]
    return Events(lcs, juns, stops, ylds)


#: A recorded yield needs the vehicle to have slowed on its approach: its least speed there
#: below this fraction of its speed at the approach's start, or below YIELD_SLOW_SPEED.
YIELD_SLOW_FRACTION = 0.8
YIELD_SLOW_SPEED = 2.0  # m/s


def _slowed(speeds: np.ndarray) -> bool:
    """The yield record's slow-down rule on one approach's speeds (m/s, in time order)."""
    return bool(speeds.min() < YIELD_SLOW_FRACTION * speeds[0]
                or speeds.min() < YIELD_SLOW_SPEED)


def _leader_runs(lead: np.ndarray, vehicles: list[str]) -> list[list]:
    """Per-step leader indices as inclusive runs ``[start, end, vehicle_id]`` (no leader: none)."""
    out: list[list] = []
    if lead.size == 0:
        return out
    change = np.flatnonzero(np.diff(lead)) + 1
    bounds = np.concatenate([[0], change, [lead.size]])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if lead[a] >= 0:
            out.append([int(a), int(b - 1), vehicles[int(lead[a])]])
    return out


def _window_truth(ch: Chunk, ev: Events, agents: list[int], w0: int, T: int) -> dict[str, Any]:
    w1 = w0 + T - 1
    out = []
    for v in agents:
        lead = ch.leader[v, w0: w1 + 1]
        out.append({
            "vehicle_id": ch.vehicles[v],
            "vtype": ch.vtype[v],
            "lane_changes": [[s - w0, d] for s, d in ev.lane_changes[v] if w0 <= s <= w1],
            "junctions": [[max(a, w0) - w0, min(b, w1) - w0, d, j]
                          for a, b, d, j, _ in ev.junctions[v] if a <= w1 and b >= w0],
            "stops": [[max(a, w0) - w0, min(b, w1) - w0] for a, b in ev.stops[v]
                      if a <= w1 and b >= w0],
            "leader": _leader_runs(lead, ch.vehicles),
            "yields": [[s - w0, ch.vehicles[o]] for s, o in ev.yields[v] if w0 <= s <= w1],
        })
    return {"net": {"kind": ch.kind, "junction_type": ch.junction_type, "seed": ch.seed},
            "agents": out}


# ----------------------------------------------------------------------------- windows
def classify(ch: Chunk, ev: Events, v: int, w0: int, cfg: SimConfig) -> str:
    t0 = w0 + cfg.n_past - 1
    end = w0 + cfg.n_past + cfg.n_future - 1
    for a, _b, _d, _j, _l in ev.junctions[v]:
        if t0 + 10 <= a <= end:
            return "junction"
    if any(t0 < s <= end for s, _ in ev.lane_changes[v]):
        return "lane_change"
    # a stop that begins or ends in the future; standing still throughout (parked, or
    # waiting at a red light the whole window) is trivial
    if any(t0 < a <= end or t0 <= b < end for a, b in ev.stops[v]):
        return "stop"
    sp = ch.speed[v, t0: end + 1]
    if sp.max() - sp.min() > 3.0:
        return "speed_change"
    return "trivial"


def chunk_windows(ch: Chunk, cfg: SimConfig, rng: np.random.Generator) -> tuple[list, dict]:
    ev = chunk_events(ch)
    T = cfg.n_past + cfg.n_future
    first = int(round(cfg.warmup / 0.1))
    cands = []
    kinds = {"junction": 0, "lane_change": 0, "stop": 0, "speed_change": 0, "trivial": 0}
    kept = dict.fromkeys(kinds, 0)
    V, S = ch.valid.shape
    # windows where the focal vehicle is valid on all T steps (cumulative sum trick)
    cs = np.concatenate([np.zeros((V, 1), np.int64), np.cumsum(ch.valid, axis=1)], axis=1)
    for v in range(V):
        full = (cs[v, T:] - cs[v, :-T]) == T  # full[w0]: valid on w0..w0+T-1
        starts = np.flatnonzero(full)
        starts = starts[(starts >= first) & (starts % cfg.stride == 0)]
        for w0 in starts.tolist():
            k = classify(ch, ev, v, w0, cfg)
            kinds[k] += 1
            if k == "trivial" and rng.random() >= cfg.keep_trivial:
                continue
            cands.append((v, w0, k))
    cands = _stratified(cands, cfg, rng)
    for _, _, k in cands:
        kept[k] += 1
    return cands, {"candidates": kinds, "kept": kept, "events": ev}


#: Target share of each window kind among the kept windows (rebalanced when a kind runs short).
KIND_SHARE = {"junction": 0.35, "lane_change": 0.15, "stop": 0.15, "speed_change": 0.15,
              "trivial": 0.20}


def _stratified(cands: list, cfg: SimConfig, rng: np.random.Generator) -> list:
    """Pick up to ``windows_per_chunk`` windows, aiming at :data:`KIND_SHARE` per kind.

    Kinds with fewer windows than their share give their quota to the others. Output is in
    (vehicle, start) order, so it does not depend on the RNG beyond the choice.
    """
    n = min(cfg.windows_per_chunk, len(cands))
    by_kind: dict[str, list[int]] = {}
    for i, (_, _, k) in enumerate(cands):
        by_kind.setdefault(k, []).append(i)
    quota = {k: 0 for k in by_kind}
    left = n
    open_kinds = set(by_kind)
    while left > 0 and open_kinds:
        total = sum(KIND_SHARE[k] for k in open_kinds)
        give = {k: max(1, int(left * KIND_SHARE[k] / total)) for k in sorted(open_kinds)}
        for k in sorted(open_kinds):
            g = min(give[k], len(by_kind[k]) - quota[k], left)
            quota[k] += g
            left -= g
            if quota[k] >= len(by_kind[k]):
                open_kinds.discard(k)
            if left == 0:
                break
    chosen: list[int] = []
    for k in sorted(by_kind):
        idx = by_kind[k]
        chosen += [idx[j] for j in rng.choice(len(idx), quota[k], replace=False)]
    return [cands[i] for i in sorted(chosen)]


def window_scene(ch: Chunk, ev: Events, v: int, w0: int, cfg: SimConfig, chunk: int,
                 kind: str) -> Scene:
    T = cfg.n_past + cfg.n_future
    t0 = w0 + cfg.n_past - 1
    sl = slice(w0, w0 + T)
    others = np.flatnonzero(ch.valid[:, t0])
    others = others[others != v]
    p0 = np.array([ch.x[v, t0], ch.y[v, t0]])
    if others.size:
        d = np.hypot(ch.x[others, t0] - p0[0], ch.y[others, t0] - p0[1])
        order = np.argsort(d, kind="stable")
        others = others[order][d[order] <= cfg.neighbor_radius][: cfg.max_agents - 1]
    agents = [v] + others.tolist()
    pos = np.stack([ch.x[agents, sl], ch.y[agents, sl]], -1).astype(np.float32)
    yaw = np.deg2rad(90.0 - ch.angle[agents, sl])
    yaw = ((yaw + np.pi) % (2 * np.pi) - np.pi).astype(np.float32)
    spd = ch.speed[agents, sl]
    vel = np.stack([spd * np.cos(yaw), spd * np.sin(yaw)], -1).astype(np.float32)
    valid = ch.valid[agents, sl]
    near = ch.net.lanes_near(p0, cfg.lane_radius)
    lanes = tuple(ch.net.lanes[k] for k in near.tolist())
    return Scene(
        scenario_id=f"sumo-s{cfg.seed}-c{chunk:04d}-v{ch.vehicles[v]}-t{w0}",
        source="sumo", dt=0.1, n_past=cfg.n_past,
        track_ids=tuple(ch.vehicles[a] for a in agents),
        agent_types=tuple(VTYPES.get(ch.vtype[a], VTYPES["car"])[0] for a in agents),
        positions=pos, heading=yaw, velocity=vel, valid=valid, focal=0, lanes=lanes,
        meta={"sumo": {**_window_truth(ch, ev, agents, w0, T), "window_kind": kind}},
    )


def simulate(cfg: SimConfig, progress: Callable[[int], None] | None = None,
             stats: dict | None = None, workdir: str | os.PathLike | None = None) -> Iterator[Scene]:
    """Yield ``cfg.scenes`` simulated scenes, chunk by chunk (deterministic for a seed).

    ``stats`` (if given) is filled with the window-kind counts and the chunks' network kinds.
    With ``cfg.workers > 1``, that many chunks are simulated ahead in parallel (SUMO runs as
    separate processes); the output order and content do not depend on it.
    """
    cfg.validate()
    stats = stats if stats is not None else {}
    stats.setdefault("chunks", [])
    stats.setdefault("window_kinds", {})
    stats.setdefault("candidate_kinds", {})
    tmp = Path(tempfile.mkdtemp(prefix="nlcap-sumo-", dir=workdir))
    done = 0
    try:
        with ThreadPoolExecutor(max_workers=max(1, cfg.workers)) as pool:
            ahead = max(1, cfg.workers)
            per = max(1, cfg.windows_per_chunk)

            def look_ahead(chunk: int, left: int) -> None:
                # the chunks after ``chunk`` that ``left`` more scenes need at the least (a
                # chunk gives at most windows_per_chunk): a chunk simulated for nothing
                # cannot be stopped, and the pool waits for it
                for c in range(chunk + 1, chunk + 1 + min(ahead, -(-left // per))):
                    if c not in futures:
                        futures[c] = pool.submit(simulate_chunk, cfg, c, tmp)

            futures: dict = {}
            look_ahead(-1, cfg.scenes)
            chunk = 0
            while done < cfg.scenes:
                if chunk not in futures:
                    futures[chunk] = pool.submit(simulate_chunk, cfg, chunk, tmp)
                ch = futures.pop(chunk).result()
                rng = np.random.default_rng([cfg.seed, chunk, 7])
                wins, counts = chunk_windows(ch, cfg, rng)
                look_ahead(chunk, cfg.scenes - done - min(len(wins), cfg.scenes - done))
                stats["chunks"].append({"chunk": chunk, "kind": ch.kind,
                                        "junction_type": ch.junction_type,
                                        "vehicles": len(ch.vehicles), "windows": len(wins)})
                ev = counts["events"]
                for v, w0, kind in wins:
                    if done >= cfg.scenes:
                        break
                    sc = window_scene(ch, ev, v, w0, cfg, chunk, kind)
                    stats["window_kinds"][kind] = stats["window_kinds"].get(kind, 0) + 1
                    done += 1
                    if progress:
                        progress(1)
                    yield sc
                for k, n in counts["candidates"].items():
                    stats["candidate_kinds"][k] = stats["candidate_kinds"].get(k, 0) + n
                del ch, wins
                chunk += 1
            for f in futures.values():
                f.cancel()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def config_dict(cfg: SimConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["net_kinds"] = list(cfg.net_kinds)
    return d


def simulate_dataset(cfg: SimConfig, out: str | os.PathLike, overwrite: bool = False,
                     progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Simulate ``cfg.scenes`` scenes straight into an Arrow dataset at ``out`` (atomic).

    The summary (``nlcap.json``) records the settings, the kind of every kept window
    (``window_kinds``), the kinds among all candidate windows and each chunk's network.
    """
    from ..data import write_scenes

    stats: dict = {}
    return write_scenes(
        simulate(cfg, progress=progress, stats=stats), out, overwrite=overwrite,
        extra=lambda: {"simulation": config_dict(cfg),
                       "window_kinds": stats.get("window_kinds", {}),
                       "candidate_kinds": stats.get("candidate_kinds", {}),
                       "chunks": stats.get("chunks", [])})
