"""SUMO road networks of five families (SUMO tools via `pipeline.synth.sumo`).

`build_network(family, seed, workdir)` draws the parameters of a family from `seed` (numpy's
default_rng) and builds the network with SUMO's own tools: `netgenerate --grid` for the grid
family, plain node/edge/connection XML fed to `netconvert` for the others (edge `shape`s give
the curvature). Demand for a network is made by `pipeline.synth.demand.build_demand`.

Each family's drawn parameters are a frozen dataclass with a `draw(rng)` classmethod (the draws
are made in a fixed order, so a seed always gives the same network); what is drawn while
building (junction types of a grid, side-road and ramp placement along an alignment) is listed
in the builder. All lanes are 3.2-3.7 m wide.

    family      params class        what it builds
    grid        GridParams          netgenerate grid of 3-5 x 3-5 blocks of 80-150 m (jittered
                                    nodes, 60-120 m stubs at the border); local streets of 1-2
                                    lanes at 11.1 or 13.9 m/s, one arterial row and column of
                                    2-3 lanes at 13.9 or 16.7 m/s; traffic lights, two-way stops,
                                    all-way stops and yield junctions; sidewalks and crosswalks
    roundabout  RoundaboutParams    a one-way ring (radius 14-27 m, 1-2 lanes, 7-9 m/s) with 3-5
                                    two-way approach roads of 100-200 m and 1-2 lanes per
                                    direction; sidewalks and crosswalks
    rural       RuralParams,        a curvy two-lane road of 1-3 km (tangents, clothoid spirals
                SideRoad            and arcs of radius >= 60 m), 22.2-25 m/s, with 0-2 minor
                                    side roads (stop or yield)
    highway     HighwayParams,      2.5-4 km, 2-4 lanes per direction at 27.8-33.3 m/s,
                RampParams          carriageways 4-12 m apart (median), per direction one
                                    on-ramp with a 150-300 m acceleration lane and one off-ramp
                                    with a 100-200 m deceleration lane
    tjunction   TJunctionParams     a main road (1-2 lanes per direction, 13.9 or 16.7 m/s) with
                                    1-3 T-junctions (two-way stop, yield or traffic light), roads
                                    of 100-200 m; sidewalks, crosswalks

`Network.params` records the drawn parameters and a few derived values (road length, entries,
junction counts) as plain JSON types; callers write it to `summary.json`.

Determinism and atomicity (see `pipeline.synth.sumo`): every tool gets `--seed`, the dated
SUMO header is replaced, and only the finished .net.xml is moved into `workdir`, so the same
(family, seed) gives byte-identical files wherever `workdir` is.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.synth.sumo import Scratch, finalize, run_tool, sumo_binary
from pipeline.util.input_error import InputError

FAMILIES = ("grid", "roundabout", "rural", "highway", "tjunction")
CITY_FAMILIES = frozenset({"grid", "roundabout", "tjunction"})  # sidewalks, bicycles, pedestrians


@dataclass(frozen=True)
class Network:
    """A built network. `params` records the family's drawn parameters (its params dataclass,
    angles in degrees) and derived values such as `road_km` and `entries`, in plain JSON types."""

    family: str
    seed: int
    net_path: Path  # the .net.xml
    params: dict
    has_sidewalks: bool
    highway: bool  # True for the highway family (lane centres are WOMD type 1 "freeway")


def _f(x: float) -> str:
    return f"{x:.2f}"


def _shape(points: np.ndarray) -> str:
    return " ".join(f"{_f(x)},{_f(y)}" for x, y in points)


def _r(x: float, nd: int = 2) -> float:
    return round(float(x), nd)


@dataclass
class _Plain:
    """Plain-XML network description (nodes, edges, connections, roundabouts) for netconvert."""

    nodes: list[dict] = field(default_factory=list)
    edges: list[dict] = field(default_factory=list)
    connections: list[dict] = field(default_factory=list)
    roundabouts: list[dict] = field(default_factory=list)

    def node(self, nid: str, xy, ntype: str = "priority") -> str:
        self.nodes.append({"id": nid, "x": _f(xy[0]), "y": _f(xy[1]), "type": ntype})
        return nid

    def edge(self, eid: str, frm: str, to: str, lanes: int, speed: float, width: float, priority: int, **kw) -> str:
        e = {"id": eid, "from": frm, "to": to, "priority": str(priority), "numLanes": str(lanes)}
        e.update({"speed": _f(speed), "width": _f(width)})
        if "shape" in kw:
            kw["shape"] = _shape(np.asarray(kw["shape"]))
        e.update({k: str(v) for k, v in kw.items()})
        self.edges.append(e)
        return eid

    def connect(self, frm: str, to: str, from_lane: int, to_lane: int) -> None:
        self.connections.append({"from": frm, "to": to, "fromLane": str(from_lane), "toLane": str(to_lane)})

    def write(self, folder: Path) -> list[str]:
        """Write the files; returns the netconvert arguments that load them."""

        def tag(name: str, attrs: dict) -> str:
            body = " ".join(f'{k}="{v}"' for k, v in attrs.items())
            return f"    <{name} {body}/>\n"

        nod, edg, con = folder / "plain.nod.xml", folder / "plain.edg.xml", folder / "plain.con.xml"
        nod.write_text("<nodes>\n" + "".join(tag("node", n) for n in self.nodes) + "</nodes>\n")
        edg.write_text(
            "<edges>\n"
            + "".join(tag("edge", e) for e in self.edges)
            + "".join(tag("roundabout", r) for r in self.roundabouts)
            + "</edges>\n"
        )
        args = ["--node-files", str(nod), "--edge-files", str(edg)]
        if self.connections:
            con.write_text(
                "<connections>\n" + "".join(tag("connection", c) for c in self.connections) + "</connections>\n"
            )
            args += ["--connection-files", str(con)]
        return args


class _Alignment:
    """A smooth road centre line from a piecewise-linear curvature profile.

    Tangents (curvature 0), clothoid spirals (curvature linear in arc length) and circular arcs
    (constant curvature 1/R) alternate, as in road design; the heading stays within
    `max_dev_deg` of the initial heading so the road never loops back onto itself.
    """

    def __init__(
        self,
        rng: np.random.Generator,
        length: float,
        *,
        radius: tuple[float, float],
        turn_deg: tuple[float, float],
        tangent: tuple[float, float],
        spiral: tuple[float, float],
        max_dev_deg: float,
        heading0: float,
        ds: float = 1.0,
    ) -> None:
        ks, kk = [0.0], [0.0]
        s, dev, max_dev = 0.0, 0.0, math.radians(max_dev_deg)
        self.min_radius = math.inf
        while s < length:
            s += float(rng.uniform(*tangent))
            ks.append(s)
            kk.append(0.0)
            big_r = float(rng.uniform(*radius))
            delta = math.radians(float(rng.uniform(*turn_deg)))
            sign = float(rng.choice([-1.0, 1.0]))
            if abs(dev) > max_dev / 3:
                sign = -math.copysign(1.0, dev)
            delta = min(delta, max_dev - sign * dev)
            if delta < math.radians(3.0):
                continue
            lsp = min(float(rng.uniform(*spiral)), big_r * delta / 2)
            arc = big_r * delta - lsp  # total turn: (arc + lsp) / R == delta
            ks += [s + lsp, s + lsp + arc, s + 2 * lsp + arc]
            kk += [sign / big_r, sign / big_r, 0.0]
            s += 2 * lsp + arc
            dev += sign * delta
            self.min_radius = min(self.min_radius, big_r)
        n = math.ceil(length / ds)
        self.s = np.linspace(0.0, length, n + 1)
        kappa = np.interp(self.s, ks, kk)
        step = np.diff(self.s)
        self.heading = heading0 + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * step)])
        mid = 0.5 * (self.heading[1:] + self.heading[:-1])
        self.x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * step)])
        self.y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * step)])
        self.length = length
        self.max_turn_deg = float(np.degrees(self.heading.max() - self.heading.min()))

    def point(self, s, lateral=0.0) -> np.ndarray:
        """Points at arc length s, `lateral` metres to the right of the direction of increasing s."""
        s = np.asarray(s, dtype=np.float64)
        h = np.interp(s, self.s, self.heading)
        x = np.interp(s, self.s, self.x) + lateral * np.sin(h)
        y = np.interp(s, self.s, self.y) - lateral * np.cos(h)
        return np.stack([x, y], axis=-1)

    def samples(self, s0: float, s1: float, step: float) -> np.ndarray:
        n = max(1, math.ceil(abs(s1 - s0) / step))
        return np.linspace(s0, s1, n + 1)


def _pick(rng: np.random.Generator, options: dict[str, float]) -> str:
    names = list(options)
    p = np.asarray([options[k] for k in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def _netconvert_common(seed: int, lane_width: float, city: bool) -> list[str]:
    args = [
        "--seed", str(seed),
        "--default.lanewidth", _f(lane_width),
        "--no-turnarounds", "true",
        "--junctions.corner-detail", "5",
        "--tls.default-type", "static",
        "--no-warnings", "true",
    ]  # fmt: skip
    if city:
        args += [
            "--sidewalks.guess", "true",
            "--sidewalks.guess.min-speed", "5",
            "--sidewalks.guess.max-speed", "17",
            "--default.sidewalk-width", "2.0",
            "--crossings.guess", "true",
            "--crossings.guess.speed-threshold", "17",
            "--default.crossing-width", "4.0",
            "--default.junctions.radius", "6",
        ]  # fmt: skip
    return args


# ---- grid


@dataclass(frozen=True)
class GridParams:
    """A netgenerate grid; node columns and rows are counted from 0 (fringe stubs lie outside).

    Junction types (traffic light where the arterials cross; light, two-way stop or yield along
    an arterial; all-way stop, two-way stop, light or yield elsewhere) and which lights run half
    a cycle offset are drawn while building, node by node, after these.
    """

    blocks_x: int  # blocks along x (3-5); blocks_x + 1 node columns
    blocks_y: int  # blocks along y (3-5); blocks_y + 1 node rows
    block_length_x_m: float  # block length along x, m (80-150)
    block_length_y_m: float  # block length along y, m (80-150)
    attach_length_m: float  # stub roads at the border, m (60-120)
    perturb_sd_m: float  # standard deviation of the node jitter, m (0-3; normal, cut at 2.5 sd)
    lane_width_m: float  # m (3.2-3.6)
    lanes_local: int  # lanes per direction of local streets (1-2)
    lanes_arterial: int  # lanes per direction of the arterial row and column (2-3, >= lanes_local)
    speed_local_mps: float  # speed limit of local streets, m/s (11.11 or 13.89)
    speed_arterial_mps: float  # speed limit of the arterials, m/s (13.89 or 16.67)
    arterial_row: int  # node row of the arterial along x (1 .. blocks_y - 1)
    arterial_col: int  # node column of the arterial along y (1 .. blocks_x - 1)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> GridParams:
        bx, by = int(rng.integers(3, 6)), int(rng.integers(3, 6))
        lanes_local = int(rng.integers(1, 3))
        return cls(  # keyword arguments are evaluated, and so drawn, in this order
            blocks_x=bx,
            blocks_y=by,
            block_length_x_m=_r(rng.uniform(80, 150), 1),
            block_length_y_m=_r(rng.uniform(80, 150), 1),
            attach_length_m=_r(rng.uniform(60, 120), 1),
            perturb_sd_m=_r(rng.uniform(0.0, 3.0)),
            lane_width_m=_r(rng.uniform(3.2, 3.6)),
            lanes_local=lanes_local,
            lanes_arterial=int(rng.integers(max(2, lanes_local), 4)),
            speed_local_mps=float(rng.choice([11.11, 13.89])),
            speed_arterial_mps=float(rng.choice([13.89, 16.67])),
            arterial_row=int(rng.integers(1, by)),
            arterial_col=int(rng.integers(1, bx)),
        )


def _grid_index(node_id: str, nx: int, ny: int) -> tuple[int, int]:
    """(column, row) of a netgenerate grid node; fringe nodes lie one step outside the grid."""
    m = re.fullmatch(r"([A-Z]+)(\d+)", node_id)
    if m:
        col = 0
        for ch in m.group(1):
            col = col * 26 + (ord(ch) - 64)
        return col - 1, int(m.group(2))
    m = re.fullmatch(r"(left|right|bottom|top)(\d+)", node_id)
    if not m:
        raise InputError(f"netgenerate wrote an unexpected grid node id '{node_id}'")
    k = int(m.group(2))
    return {"left": (-1, k), "right": (nx, k), "bottom": (k, -1), "top": (k, ny)}[m.group(1)]


def _build_grid(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    g = GridParams.draw(rng)
    p = asdict(g)
    nx, ny = g.blocks_x + 1, g.blocks_y + 1
    sd = g.perturb_sd_m
    perturb = f"normc(0,{sd:.2f},{-2.5 * sd:.2f},{2.5 * sd:.2f})" if sd > 0 else "0"
    run_tool(
        "netgenerate",
        [
            sumo_binary("netgenerate"), "--grid",
            "--grid.x-number", str(nx), "--grid.y-number", str(ny),
            "--grid.x-length", _f(g.block_length_x_m), "--grid.y-length", _f(g.block_length_y_m),
            "--grid.attach-length", _f(g.attach_length_m),
            "--perturb-x", perturb, "--perturb-y", perturb,
            "--alphanumerical-ids", "true", "--seed", str(seed),
            "--default.lanewidth", _f(g.lane_width_m), "-L", "1",
            "--plain-output-prefix", str(tmp / "grid"), "--no-warnings", "true",
        ],
        tmp,
    )  # fmt: skip
    nodes = ET.parse(tmp / "grid.nod.xml").getroot().findall("node")
    edges = ET.parse(tmp / "grid.edg.xml").getroot().findall("edge")
    idx = {n.get("id"): _grid_index(n.get("id"), nx, ny) for n in nodes}
    plain = _Plain()
    w = g.lane_width_m

    def arterial(frm: str, to: str) -> bool:
        (c0, r0), (c1, r1) = idx[frm], idx[to]
        return (r0 == r1 == g.arterial_row) or (c0 == c1 == g.arterial_col)

    road_len = 0.0
    pos = {n.get("id"): (float(n.get("x")), float(n.get("y"))) for n in nodes}
    for e in edges:
        frm, to = e.get("from"), e.get("to")
        horizontal = idx[frm][1] == idx[to][1]
        if arterial(frm, to):
            lanes, speed, prio = g.lanes_arterial, g.speed_arterial_mps, 3
        else:
            lanes, speed, prio = g.lanes_local, g.speed_local_mps, 2 if horizontal else 1
        plain.edge(e.get("id"), frm, to, lanes, speed, w, prio)
        road_len += 0.5 * math.dist(pos[frm], pos[to])

    types = {"traffic_light": 0, "priority": 0, "priority_stop": 0, "allway_stop": 0}
    tls_nodes = []
    for n in nodes:
        nid = n.get("id")
        c, r = idx[nid]
        if not (0 <= c < nx and 0 <= r < ny):
            plain.node(nid, pos[nid], "priority")
            continue
        on_row, on_col = r == g.arterial_row, c == g.arterial_col
        if on_row and on_col:
            t = "traffic_light"
        elif on_row or on_col:
            t = _pick(rng, {"traffic_light": 0.7, "priority_stop": 0.25, "priority": 0.05})
        else:
            t = _pick(rng, {"allway_stop": 0.3, "priority_stop": 0.3, "traffic_light": 0.25, "priority": 0.15})
        types[t] += 1
        if t == "traffic_light":
            tls_nodes.append(nid)
        plain.node(nid, pos[nid], t)
    p["junction_types"] = types
    p["entries"] = 2 * (nx + ny)
    p["road_km"] = _r(road_len / 1000.0, 3)
    half = [nid for nid in tls_nodes if rng.random() < 0.5]
    args = plain.write(tmp) + _netconvert_common(seed, w, city=True)
    if half:
        args += ["--tls.half-offset", ",".join(half)]
    return p, args


# ---- roundabout


@dataclass(frozen=True)
class RoundaboutParams:
    """A one-way (counter-clockwise) ring with two-way approach roads ("arms")."""

    arms: int  # approach roads (3-5)
    lanes: int  # lanes of the ring and per direction of each approach (1-2)
    lane_width_m: float  # m (3.2-3.6)
    ring_radius_m: float  # radius of the ring's inner edge, m (14-22; +3 with 2 lanes, +2 with 5 arms)
    arm_angles_rad: tuple[float, ...]  # direction of each arm from the centre, rad CCW from +x in [0, 2 pi), sorted
    arm_lengths_m: tuple[float, ...]  # length of each arm from the ring's outer kerb, m (100-200), in arm order
    speed_approach_mps: float  # speed limit of the arms, m/s (11.11 or 13.89)
    speed_ring_mps: float  # speed limit on the ring, m/s (7-9)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> RoundaboutParams:
        arms = int(rng.integers(3, 6))
        lanes = int(rng.integers(1, 3))
        w = _r(rng.uniform(3.2, 3.6))
        radius = _r(rng.uniform(14.0, 22.0) + (3.0 if lanes == 2 else 0.0) + (2.0 if arms == 5 else 0.0), 1)
        base = float(rng.uniform(0, 2 * math.pi))  # evenly spread arms, rotated and jittered
        jitter = rng.uniform(-0.25, 0.25, arms) * (2 * math.pi / arms)
        angles = sorted((base + 2 * math.pi * i / arms + float(jitter[i])) % (2 * math.pi) for i in range(arms))
        lengths = tuple(_r(v, 1) for v in rng.uniform(100, 200, arms))
        return cls(
            arms=arms,
            lanes=lanes,
            lane_width_m=w,
            ring_radius_m=radius,
            arm_angles_rad=tuple(angles),
            arm_lengths_m=lengths,
            speed_approach_mps=float(rng.choice([11.11, 13.89])),
            speed_ring_mps=_r(rng.uniform(7.0, 9.0)),
        )


def _build_roundabout(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    q = RoundaboutParams.draw(rng)
    arms, lanes, w, radius, angles = q.arms, q.lanes, q.lane_width_m, q.ring_radius_m, q.arm_angles_rad
    p = {
        "arms": arms,
        "lanes": lanes,
        "ring_lanes": lanes,
        "lane_width_m": w,
        "ring_radius_m": radius,
        "arm_angles_deg": [_r(math.degrees(a), 1) for a in angles],
        "arm_lengths_m": list(q.arm_lengths_m),
        "speed_approach_mps": q.speed_approach_mps,
        "speed_ring_mps": q.speed_ring_mps,
        "entries": arms,
    }
    plain = _Plain()
    ring_nodes, ring_edges = [], []
    for i, a in enumerate(angles):
        ring_nodes.append(plain.node(f"r{i}", (radius * math.cos(a), radius * math.sin(a)), "priority"))
    for i, a in enumerate(angles):
        b = angles[(i + 1) % arms] + (2 * math.pi if i + 1 == arms else 0.0)  # counter-clockwise
        n = max(3, math.ceil((b - a) / math.radians(6)))
        t = np.linspace(a, b, n + 1)
        pts = np.stack([radius * np.cos(t), radius * np.sin(t)], axis=1)
        eid = plain.edge(
            f"ring{i}", ring_nodes[i], ring_nodes[(i + 1) % arms], lanes, q.speed_ring_mps, w, 3, shape=pts
        )
        ring_edges.append(eid)
    road = 2 * math.pi * radius
    for i, (a, length) in enumerate(zip(angles, q.arm_lengths_m, strict=True)):
        reach = radius + lanes * w + 2.0 + length  # arm length counted from the ring's outer kerb
        far = plain.node(f"a{i}", (reach * math.cos(a), reach * math.sin(a)))
        plain.edge(f"in{i}", far, ring_nodes[i], lanes, q.speed_approach_mps, w, 2)
        plain.edge(f"out{i}", ring_nodes[i], far, lanes, q.speed_approach_mps, w, 2)
        road += length
    plain.roundabouts.append({"nodes": " ".join(ring_nodes), "edges": " ".join(ring_edges)})
    p["road_km"] = _r(road / 1000.0, 3)
    args = plain.write(tmp) + _netconvert_common(seed, w, city=True) + ["--roundabouts.guess", "true"]
    return p, args


# ---- rural


@dataclass(frozen=True)
class RuralParams:
    """A two-lane road (one lane per direction) along a random `_Alignment`.

    Drawn after these, in order: the alignment (tangents of 80-400 m, spirals of 30-80 m, arcs
    turning 15-90 deg, heading within 75 deg of the start), the number of side roads (0, 1 or 2
    with probabilities 0.25, 0.45, 0.3) and one `SideRoad` each.
    """

    length_m: float  # length of the main road's centre line, m (1000-3000)
    radius_lo_m: float  # arc radii are drawn from [radius_lo_m, radius_hi_m]; m (60-150)
    radius_hi_m: float  # m (250-600)
    lane_width_m: float  # m (3.2-3.6)
    speed_mps: float  # speed limit of the main road, m/s (22.2-25)
    heading0_rad: float  # heading at the start of the road, rad CCW from +x (-pi to pi)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> RuralParams:
        return cls(  # keyword arguments are evaluated, and so drawn, in this order
            length_m=_r(rng.uniform(1000, 3000), 1),
            radius_lo_m=_r(rng.uniform(60, 150), 1),
            radius_hi_m=_r(rng.uniform(250, 600), 1),
            lane_width_m=_r(rng.uniform(3.2, 3.6)),
            speed_mps=_r(rng.uniform(22.2, 25.0)),
            heading0_rad=float(rng.uniform(-math.pi, math.pi)),
        )


@dataclass(frozen=True)
class SideRoad:
    """A candidate minor road of a rural network (one lane per direction). It is dropped when it
    meets the main road within 300 m of an earlier side road, or when on neither side it clears
    the main road (25 m, its far end 60 m) and the earlier side roads (40 m)."""

    s_m: float  # junction position along the main road, m (20-80 % of its length)
    length_m: float  # m (150-400)
    side: float  # side tried first: +1 right, -1 left of the main road's direction (then the other)
    angle_rad: float  # angle between the main road's direction and the side road, rad (65-115 deg)
    junction: str  # SUMO node type of the junction: "priority_stop" (two-way stop) or "priority" (yield)
    speed_mps: float  # speed limit, m/s (13.89 or 16.67)

    @classmethod
    def draw(cls, rng: np.random.Generator, main_length_m: float) -> SideRoad:
        return cls(  # keyword arguments are evaluated, and so drawn, in this order
            s_m=float(rng.uniform(0.2, 0.8) * main_length_m),
            length_m=float(rng.uniform(150, 400)),
            side=1.0 if rng.random() < 0.5 else -1.0,
            angle_rad=math.radians(float(rng.uniform(65, 115))),
            junction=_pick(rng, {"priority_stop": 0.6, "priority": 0.4}),
            speed_mps=float(rng.choice([13.89, 16.67])),
        )


def _build_rural(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    q = RuralParams.draw(rng)
    length, r_lo, r_hi, w, speed = q.length_m, q.radius_lo_m, q.radius_hi_m, q.lane_width_m, q.speed_mps
    align = _Alignment(
        rng, length, radius=(r_lo, r_hi), turn_deg=(15, 90), tangent=(80, 400), spiral=(30, 80),
        max_dev_deg=75, heading0=q.heading0_rad,
    )  # fmt: skip
    n_side = int(rng.choice([0, 1, 2], p=[0.25, 0.45, 0.3]))
    p = {
        "length_m": length,
        "radius_range_m": [r_lo, r_hi],
        "min_radius_m": _r(align.min_radius if math.isfinite(align.min_radius) else r_hi, 1),
        "total_turn_deg": _r(align.max_turn_deg, 1),
        "lane_width_m": w,
        "lanes_per_direction": 1,
        "speed_mps": speed,
        "heading0_deg": _r(math.degrees(q.heading0_rad), 1),
    }
    from shapely.geometry import LineString, Point

    main_line = LineString(align.point(align.s[::5]))
    sides = []
    for _ in range(n_side):
        cand = SideRoad.draw(rng, length)
        s_j, side, ang = cand.s_m, cand.side, cand.angle_rad
        if any(abs(s_j - o["s_m"]) < 300 for o in sides):
            continue
        j = align.point(s_j)
        h = float(np.interp(s_j, align.s, align.heading))
        for sgn in (side, -side):  # try the drawn side, then the other one
            d = h - sgn * ang  # sgn > 0: to the right of the direction of travel
            end = j + cand.length_m * np.array([math.cos(d), math.sin(d)])
            seg = LineString([j + 30 * np.array([math.cos(d), math.sin(d)]), end])
            clear = seg.distance(main_line) > 25 and Point(end).distance(main_line) > 60
            if clear and all(seg.distance(o["line"]) > 40 for o in sides):
                sides.append({"s_m": s_j, "end": end, "type": cand.junction, "speed": cand.speed_mps, "line": seg,
                              "side": "right" if sgn > 0 else "left", "length": cand.length_m})  # fmt: skip
                break
    sides.sort(key=lambda o: o["s_m"])
    p["side_roads"] = [
        {"s_m": _r(o["s_m"], 1), "length_m": _r(o["length"], 1), "side": o["side"], "junction": o["type"],
         "speed_mps": o["speed"]}
        for o in sides
    ]  # fmt: skip
    plain = _Plain()
    cuts = [0.0] + [o["s_m"] for o in sides] + [length]
    names = [plain.node("n0", align.point(0.0))]
    for k, o in enumerate(sides):
        names.append(plain.node(f"j{k}", align.point(o["s_m"]), o["type"]))
    names.append(plain.node("n1", align.point(length)))
    for k in range(len(cuts) - 1):
        pts = align.point(align.samples(cuts[k], cuts[k + 1], 5.0))
        plain.edge(f"m{k}", names[k], names[k + 1], 1, speed, w, 3, shape=pts)
        plain.edge(f"m{k}r", names[k + 1], names[k], 1, speed, w, 3, shape=pts[::-1])
    road = length
    for k, o in enumerate(sides):
        far = plain.node(f"s{k}", o["end"])
        plain.edge(f"side{k}in", far, f"j{k}", 1, o["speed"], w, 1)
        plain.edge(f"side{k}out", f"j{k}", far, 1, o["speed"], w, 1)
        road += o["length"]
    p["entries"] = 2 + len(sides)
    p["road_km"] = _r(road / 1000.0, 3)
    args = plain.write(tmp) + _netconvert_common(seed, w, city=False)
    return p, args


# ---- highway


@dataclass(frozen=True)
class HighwayParams:
    """Two separate carriageways along a gently curving `_Alignment`.

    Drawn after these, in order: the alignment (tangents of 300-1200 m, spirals of 100-250 m,
    arcs of radius 800-3000 m turning 5-25 deg, heading within 40 deg of the start) and one
    `RampParams` per carriageway (first the one along the alignment, then the other).
    """

    length_m: float  # length of the alignment, m (2500-4000)
    lanes_per_direction: int  # through lanes per carriageway (2-4)
    lane_width_m: float  # m (3.4-3.7)
    median_gap_m: float  # distance between the carriageways' inner (median-side) edges, m (4-12)
    speed_mps: float  # speed limit, m/s (27.78, 30.56 or 33.33)
    ramp_speed_mps: float  # speed limit on the ramps, m/s (16.7-22.2)
    heading0_rad: float  # heading at the start of the alignment, rad CCW from +x (-pi to pi)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> HighwayParams:
        return cls(  # keyword arguments are evaluated, and so drawn, in this order
            length_m=_r(rng.uniform(2500, 4000), 1),
            lanes_per_direction=int(rng.integers(2, 5)),
            lane_width_m=_r(rng.uniform(3.4, 3.7)),
            median_gap_m=_r(rng.uniform(4.0, 12.0)),
            speed_mps=float(rng.choice([27.78, 30.56, 33.33])),
            ramp_speed_mps=_r(rng.uniform(16.7, 22.2)),
            heading0_rad=float(rng.uniform(-math.pi, math.pi)),
        )


@dataclass(frozen=True)
class RampParams:
    """The on- and off-ramp of one carriageway; positions are travel distances along it, m."""

    on_ramp_at_m: float  # where the on-ramp joins and the acceleration lane starts (15-35 % of the length)
    accel_lane_m: float  # length of the acceleration lane, m (150-300)
    off_ramp_at_m: float  # where the deceleration lane ends and the off-ramp leaves (60-85 % of the length)
    decel_lane_m: float  # length of the deceleration lane, m (100-200)
    on_ramp_m: float  # length of the on-ramp, m (250-400, at most on_ramp_at_m - 50)
    off_ramp_m: float  # length of the off-ramp, m (250-400, at most length - off_ramp_at_m - 50)
    on_ramp_offset_m: float  # lateral distance of the on-ramp's start beyond the through lanes, m (40-80)
    off_ramp_offset_m: float  # lateral distance of the off-ramp's end beyond the through lanes, m (40-80)

    @classmethod
    def draw(cls, rng: np.random.Generator, length_m: float) -> RampParams:
        t_on = float(rng.uniform(0.15, 0.35) * length_m)
        acc = float(rng.uniform(150, 300))
        t_off = float(rng.uniform(0.6, 0.85) * length_m)
        dec = float(rng.uniform(100, 200))
        lr_on, lr_off = float(rng.uniform(250, 400)), float(rng.uniform(250, 400))
        off_on, off_off = float(rng.uniform(40, 80)), float(rng.uniform(40, 80))
        return cls(
            on_ramp_at_m=t_on,
            accel_lane_m=acc,
            off_ramp_at_m=t_off,
            decel_lane_m=dec,
            on_ramp_m=min(lr_on, t_on - 50),
            off_ramp_m=min(lr_off, length_m - t_off - 50),
            on_ramp_offset_m=off_on,
            off_ramp_offset_m=off_off,
        )


def _build_highway(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    q = HighwayParams.draw(rng)
    length, lanes, w, gap = q.length_m, q.lanes_per_direction, q.lane_width_m, q.median_gap_m
    speed, ramp_speed = q.speed_mps, q.ramp_speed_mps
    align = _Alignment(
        rng, length, radius=(800, 3000), turn_deg=(5, 25), tangent=(300, 1200), spiral=(100, 250),
        max_dev_deg=40, heading0=q.heading0_rad, ds=2.0,
    )  # fmt: skip
    p = {
        "length_m": length,
        "lanes_per_direction": lanes,
        "lane_width_m": w,
        "median_gap_m": gap,
        "speed_mps": speed,
        "ramp_speed_mps": ramp_speed,
        "min_radius_m": _r(align.min_radius if math.isfinite(align.min_radius) else 3000.0, 1),
        "total_turn_deg": _r(align.max_turn_deg, 1),
        "heading0_deg": _r(math.degrees(q.heading0_rad), 1),
        "directions": [],
    }
    plain = _Plain()

    def cw_point(d: int, t, lateral):
        """Carriageway d (+1 along the alignment, -1 against it): travel distance t, `lateral` m right
        of its median-side edge (the edge geometry; lanes spread to the right of it)."""
        t = np.asarray(t, dtype=np.float64)
        lat = gap / 2 + np.asarray(lateral, dtype=np.float64)
        return align.point(t, lat) if d > 0 else align.point(length - t, -lat)

    road = 2 * length
    for d, tag in ((1, "a"), (-1, "b")):
        ramp = RampParams.draw(rng, length)
        t_on, acc, t_off, dec = ramp.on_ramp_at_m, ramp.accel_lane_m, ramp.off_ramp_at_m, ramp.decel_lane_m
        lr_on, lr_off = ramp.on_ramp_m, ramp.off_ramp_m
        off_on, off_off = ramp.on_ramp_offset_m, ramp.off_ramp_offset_m
        stops = [0.0, t_on, t_on + acc, t_off - dec, t_off, length]
        lane_counts = [lanes, lanes + 1, lanes, lanes + 1, lanes]
        nids = [plain.node(f"{tag}{k}", cw_point(d, t, 0.0)) for k, t in enumerate(stops)]
        eids = []
        for k in range(5):
            pts = cw_point(d, np.linspace(stops[k], stops[k + 1], max(2, int(stops[k + 1] - stops[k]) // 10 + 1)), 0.0)
            eids.append(
                plain.edge(f"{tag}_hw{k}", nids[k], nids[k + 1], lane_counts[k], speed, w, 10, shape=pts,
                           disallow="pedestrian bicycle")
            )  # fmt: skip
        # on-ramp: joins tangentially, its lane continuing as the acceleration lane (lane 0)
        u = np.linspace(0.0, 1.0, 41)
        on_pts = cw_point(d, t_on - lr_on * (1 - u), lanes * w + off_on * (1 - u) ** 2)
        on_start = plain.node(f"{tag}_onramp", on_pts[0])
        on = plain.edge(
            f"{tag}_on", on_start, nids[1], 1, ramp_speed, w, 5, shape=on_pts, disallow="pedestrian bicycle"
        )
        off_pts = cw_point(d, t_off + lr_off * u, lanes * w + off_off * u**2)
        off_end = plain.node(f"{tag}_offramp", off_pts[-1])
        off = plain.edge(
            f"{tag}_off", nids[4], off_end, 1, ramp_speed, w, 5, shape=off_pts, disallow="pedestrian bicycle"
        )
        for i in range(lanes):
            plain.connect(eids[0], eids[1], i, i + 1)  # merge: through lanes shift left by one
            plain.connect(eids[1], eids[2], i + 1, i)  # end of the acceleration lane (lane 0 drops)
            plain.connect(eids[2], eids[3], i, i + 1)  # deceleration lane opens on the right
            plain.connect(eids[3], eids[4], i + 1, i)
        plain.connect(on, eids[1], 0, 0)
        plain.connect(eids[2], eids[3], 0, 0)
        plain.connect(eids[3], off, 0, 0)
        road += lr_on + lr_off
        p["directions"].append(
            {"name": tag, "on_ramp_at_m": _r(t_on, 1), "accel_lane_m": _r(acc, 1), "off_ramp_at_m": _r(t_off, 1),
             "decel_lane_m": _r(dec, 1), "on_ramp_m": _r(lr_on, 1), "off_ramp_m": _r(lr_off, 1)}
        )  # fmt: skip
    p["entries"] = 4
    p["road_km"] = _r(road / 1000.0, 3)
    args = plain.write(tmp) + _netconvert_common(seed, w, city=False)
    return p, args


# ---- T-junctions


@dataclass(frozen=True)
class TJunctionParams:
    """A straight two-way main road with minor roads ending at it in T-junctions.

    Per-junction tuples have `junctions` entries, in order along the main road.
    """

    junctions: int  # T-junctions along the main road (1-3)
    lanes_main: int  # lanes per direction of the main road (1-2)
    lanes_minor: tuple[int, ...]  # lanes per direction of each minor road (1 .. lanes_main)
    lane_width_m: float  # m (3.2-3.6)
    main_segments_m: tuple[float, ...]  # main road lengths between consecutive nodes, m (100-200; junctions + 1)
    minor_lengths_m: tuple[float, ...]  # length of each minor road, m (100-200)
    minor_sides: tuple[str, ...]  # "left" or "right" of the main road's direction
    minor_angles_deg: tuple[float, ...]  # angle between the main road's direction and each minor road, deg (75-105)
    junction_types: tuple[str, ...]  # SUMO node types: "priority_stop", "traffic_light" or "priority" (yield)
    speed_main_mps: float  # speed limit of the main road, m/s (13.89 or 16.67)
    heading_rad: float  # direction of the main road, rad CCW from +x (-pi to pi)
    speed_minor_mps: float = 11.11  # speed limit of the minor roads, m/s (fixed)

    @classmethod
    def draw(cls, rng: np.random.Generator) -> TJunctionParams:
        k = int(rng.integers(1, 4))
        lanes = int(rng.integers(1, 3))
        w = _r(rng.uniform(3.2, 3.6))
        heading = float(rng.uniform(-math.pi, math.pi))
        seg = tuple(_r(v, 1) for v in rng.uniform(100, 200, k + 1))
        minor_len = tuple(_r(v, 1) for v in rng.uniform(100, 200, k))
        sides = tuple(str(rng.choice(["left", "right"])) for _ in range(k))
        angles = tuple(_r(v, 1) for v in rng.uniform(75, 105, k))
        jtypes = tuple(_pick(rng, {"priority_stop": 0.45, "traffic_light": 0.35, "priority": 0.2}) for _ in range(k))
        minor_lanes = tuple(int(rng.integers(1, lanes + 1)) for _ in range(k))
        return cls(
            junctions=k,
            lanes_main=lanes,
            lanes_minor=minor_lanes,
            lane_width_m=w,
            main_segments_m=seg,
            minor_lengths_m=minor_len,
            minor_sides=sides,
            minor_angles_deg=angles,
            junction_types=jtypes,
            speed_main_mps=float(rng.choice([13.89, 16.67])),
            heading_rad=heading,
        )


def _build_tjunction(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    q = TJunctionParams.draw(rng)
    k, lanes, w, heading = q.junctions, q.lanes_main, q.lane_width_m, q.heading_rad
    seg, minor_len, sides, angles = q.main_segments_m, q.minor_lengths_m, q.minor_sides, q.minor_angles_deg
    jtypes, minor_lanes = q.junction_types, q.lanes_minor
    p = {
        "junctions": k,
        "lanes_main": lanes,
        "lanes_minor": list(minor_lanes),
        "lane_width_m": w,
        "main_segments_m": list(seg),
        "minor_lengths_m": list(minor_len),
        "minor_sides": list(sides),
        "minor_angles_deg": list(angles),
        "junction_types": list(jtypes),
        "speed_main_mps": q.speed_main_mps,
        "speed_minor_mps": q.speed_minor_mps,
        "heading_deg": _r(math.degrees(heading), 1),
        "entries": k + 2,
        "road_km": _r((sum(seg) + sum(minor_len)) / 1000.0, 3),
    }
    plain = _Plain()
    u = np.array([math.cos(heading), math.sin(heading)])
    dist = np.concatenate([[0.0], np.cumsum(seg)])
    names = ["m0"] + [f"t{i}" for i in range(k)] + ["m1"]
    for i, name in enumerate(names):
        plain.node(name, dist[i] * u, jtypes[i - 1] if 0 < i <= k else "priority")
    for i in range(k + 1):
        plain.edge(f"main{i}", names[i], names[i + 1], lanes, q.speed_main_mps, w, 3)
        plain.edge(f"main{i}r", names[i + 1], names[i], lanes, q.speed_main_mps, w, 3)
    for i in range(k):
        a = math.radians(angles[i]) * (1.0 if sides[i] == "left" else -1.0)
        d = np.array([math.cos(heading + a), math.sin(heading + a)])
        far = plain.node(f"e{i}", dist[i + 1] * u + minor_len[i] * d)
        plain.edge(f"minor{i}in", far, f"t{i}", minor_lanes[i], q.speed_minor_mps, w, 1)
        plain.edge(f"minor{i}out", f"t{i}", far, minor_lanes[i], q.speed_minor_mps, w, 1)
    args = plain.write(tmp) + _netconvert_common(seed, w, city=True)
    return p, args


_BUILDERS = {
    "grid": _build_grid,
    "roundabout": _build_roundabout,
    "rural": _build_rural,
    "highway": _build_highway,
    "tjunction": _build_tjunction,
}


def check_family(family: str) -> None:
    """InputError unless `family` is one of FAMILIES."""
    if family not in FAMILIES:
        raise InputError(f"unknown network family '{family}'; expected one of {', '.join(FAMILIES)}")


def build_network(family: str, seed: int, workdir: Path) -> Network:
    """Build the network of `family` drawn from `seed` as `workdir/<family>_<seed>.net.xml`.

    The parameters drawn (the family's params dataclass: sizes, lanes, widths, speeds, junction
    types, ...) and derived values are returned in `Network.params` (plain JSON types).
    `workdir` is created if missing; only the final .net.xml is left in it (see
    `pipeline.synth.sumo` for atomicity). InputError for an unknown family or when a SUMO tool
    fails.
    """
    check_family(family)
    seed = int(seed)
    if seed < 0:
        raise InputError(f"network seed must be non-negative, got {seed}")
    workdir = Path(workdir)
    final = workdir / f"{family}_{seed}.net.xml"
    rng = np.random.default_rng([seed, FAMILIES.index(family)])
    tool_seed = seed % (2**31 - 1)
    with Scratch(workdir, f"{family}_{seed}") as tmp:
        params, args = _BUILDERS[family](rng, tool_seed, tmp)
        out = tmp / "net.xml"
        run_tool("netconvert", [sumo_binary("netconvert"), *args, "--output-file", str(out)], tmp)
        finalize(out, final, f"ecd synth network: family={family} seed={seed}, SUMO netconvert")
    return Network(
        family=family,
        seed=seed,
        net_path=final,
        params=params,
        has_sidewalks=family in CITY_FAMILIES,
        highway=family == "highway",
    )
