"""SUMO road networks of several families, and traffic demand for them.

`build_network(family, seed, workdir)` draws the generator parameters of a family from `seed`
(numpy's default_rng) and builds the network with SUMO's own tools: `netgenerate --grid` for
the grid family, plain node/edge/connection XML fed to `netconvert` for the others (edge
`shape`s give the curvature). `build_demand(net, seed, duration_s, workdir)` writes a vType
file and per-class trip files made with SUMO's `tools/randomTrips.py`.

Families (each `_build_<family>` draws its parameters; all lanes 3.2-3.7 m wide):
    grid        netgenerate grid of 3-5 x 3-5 blocks of 80-150 m (jittered nodes, 60-120 m
                stubs at the border); local streets of 1-2 lanes at 11.1 or 13.9 m/s, one
                arterial row and column of 2-3 lanes at 13.9 or 16.7 m/s; traffic lights,
                two-way stops, all-way stops and yield junctions; sidewalks and crosswalks
    roundabout  a one-way ring (radius 14-27 m, 1-2 lanes, 7-9 m/s) with 3-5 two-way approach
                roads of 100-200 m and 1-2 lanes per direction; sidewalks and crosswalks
    rural       a curvy two-lane road of 1-3 km (tangents, clothoid spirals and arcs of radius
                >= 60 m), 22.2-25 m/s, with 0-2 minor side roads (stop or yield)
    highway     2.5-4 km, 2-4 lanes per direction at 27.8-33.3 m/s, carriageways 4-12 m apart
                (median), per direction one on-ramp with a 150-300 m acceleration lane and one
                off-ramp with a 100-200 m deceleration lane
    tjunction   a main road (1-2 lanes per direction, 13.9 or 16.7 m/s) with 1-3 T-junctions
                (two-way stop, yield or traffic light), roads of 100-200 m; sidewalks, crosswalks

Determinism: every tool gets `--seed`, nothing depends on the clock, and the "generated on
<date>" header comment SUMO writes (which also records the temp paths) is removed, so the
same (family, seed) gives byte-identical files wherever `workdir` is.

Atomicity: each call works in a private scratch folder `workdir/.build-*` and moves only
finished files to their final names with `os.replace`; the scratch folder is removed on
success and on failure, so a failed call leaves no half-written final file.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

FAMILIES = ("grid", "roundabout", "rural", "highway", "tjunction")
CITY_FAMILIES = frozenset({"grid", "roundabout", "tjunction"})  # sidewalks, bicycles, pedestrians

_TOOL_TIMEOUT_S = 120
_HEADER_RE = re.compile(rb"<!-- generated on .*?-->\s*", re.DOTALL)


# --------------------------------------------------------------------------------------------
# SUMO installation


def sumo_home() -> Path:
    """The eclipse-sumo installation (bin/ and tools/); InputError if SUMO is missing."""
    candidates: list[Path] = []
    try:
        import sumo  # the eclipse-sumo wheel

        candidates.append(Path(os.path.dirname(sumo.__file__)))
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]))
    for home in candidates:
        if (home / "bin").is_dir() and (home / "tools" / "randomTrips.py").is_file():
            return home
    raise InputError("SUMO is not installed: install the 'eclipse-sumo' package (pip install eclipse-sumo==1.28.0)")


def sumo_binary(name: str) -> str:
    """Path of a SUMO executable such as "sumo", "netgenerate", "netconvert", "duarouter"."""
    home = sumo_home()
    for cand in (home / "bin" / name, home / "bin" / f"{name}.exe"):
        if cand.is_file() and os.access(cand, os.X_OK):
            return str(cand)
    raise InputError(f"SUMO executable '{name}' not found in {home / 'bin'}")


def _tool_env() -> dict[str, str]:
    home = sumo_home()
    env = dict(os.environ)
    env["SUMO_HOME"] = str(home)
    env["PATH"] = str(home / "bin") + os.pathsep + env.get("PATH", "")
    return env


def _stderr_summary(stderr: str, max_lines: int = 3) -> str:
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.lower().startswith("error") or "Error" in ln]
    picked = (errors or lines)[:max_lines]
    text = " ".join(picked) if picked else "no message on stderr"
    return text if len(text) <= 500 else text[:497] + "..."


def _run_tool(tool: str, args: list[str], cwd: Path) -> None:
    """Run one SUMO tool; InputError naming it, with the first lines of its stderr, on failure."""
    try:
        proc = subprocess.run(
            args, cwd=cwd, env=_tool_env(), capture_output=True, text=True, timeout=_TOOL_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired:
        raise InputError(f"{tool} did not finish within {_TOOL_TIMEOUT_S} s") from None
    except OSError as exc:
        raise InputError(f"{tool} could not be started: {exc}") from None
    if proc.returncode != 0:
        raise InputError(f"{tool} failed (exit code {proc.returncode}): {_stderr_summary(proc.stderr)}")


def _run_parallel(jobs: list[tuple[str, list[str]]], cwd: Path) -> None:
    """Run several tools at once (they write different files); the first failure raises."""
    env = _tool_env()
    with contextlib.ExitStack() as stack:
        procs = []
        for tool, args in jobs:
            err = stack.enter_context(tempfile.TemporaryFile(dir=cwd))
            try:
                proc = subprocess.Popen(args, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err)
            except OSError as exc:
                raise InputError(f"{tool} could not be started: {exc}") from None
            stack.callback(_reap, proc)
            procs.append((tool, proc, err))
        for tool, proc, err in procs:
            try:
                proc.wait(timeout=_TOOL_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                raise InputError(f"{tool} did not finish within {_TOOL_TIMEOUT_S} s") from None
            if proc.returncode != 0:
                err.seek(0)
                msg = err.read().decode("utf-8", "replace")
                raise InputError(f"{tool} failed (exit code {proc.returncode}): {_stderr_summary(msg)}")


def _reap(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def _finalize(tmp: Path, final: Path, note: str) -> None:
    """Drop SUMO's dated header comment, put a fixed one, and move the file to its final name."""
    data = tmp.read_bytes()
    body = _HEADER_RE.sub(b"", data)
    decl, sep, rest = body.partition(b"?>")
    if sep and decl.lstrip().startswith(b"<?xml"):
        body = decl + sep + f"\n\n<!-- {note} -->\n".encode() + rest.lstrip()
    else:
        body = f"<!-- {note} -->\n".encode() + body
    tmp.write_bytes(body)
    os.replace(tmp, final)


class _Scratch:
    """A private folder under workdir for one call; removed on exit whatever happened."""

    def __init__(self, workdir: Path, stem: str) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".build-{stem}-", dir=workdir))

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


# --------------------------------------------------------------------------------------------
# Network


@dataclass(frozen=True)
class Network:
    """A built network. `params` holds the generator parameters drawn from `seed`."""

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


def _grid_params(rng: np.random.Generator) -> dict:
    bx, by = int(rng.integers(3, 6)), int(rng.integers(3, 6))
    lanes_local = int(rng.integers(1, 3))
    p = {
        "blocks_x": bx,
        "blocks_y": by,
        "block_length_x_m": _r(rng.uniform(80, 150), 1),
        "block_length_y_m": _r(rng.uniform(80, 150), 1),
        "attach_length_m": _r(rng.uniform(60, 120), 1),
        "perturb_sd_m": _r(rng.uniform(0.0, 3.0)),
        "lane_width_m": _r(rng.uniform(3.2, 3.6)),
        "lanes_local": lanes_local,
        "lanes_arterial": int(rng.integers(max(2, lanes_local), 4)),
        "speed_local_mps": float(rng.choice([11.11, 13.89])),
        "speed_arterial_mps": float(rng.choice([13.89, 16.67])),
        "arterial_row": int(rng.integers(1, by)),
        "arterial_col": int(rng.integers(1, bx)),
    }
    return p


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
    p = _grid_params(rng)
    nx, ny = p["blocks_x"] + 1, p["blocks_y"] + 1
    sd = p["perturb_sd_m"]
    perturb = f"normc(0,{sd:.2f},{-2.5 * sd:.2f},{2.5 * sd:.2f})" if sd > 0 else "0"
    _run_tool(
        "netgenerate",
        [
            sumo_binary("netgenerate"), "--grid",
            "--grid.x-number", str(nx), "--grid.y-number", str(ny),
            "--grid.x-length", _f(p["block_length_x_m"]), "--grid.y-length", _f(p["block_length_y_m"]),
            "--grid.attach-length", _f(p["attach_length_m"]),
            "--perturb-x", perturb, "--perturb-y", perturb,
            "--alphanumerical-ids", "true", "--seed", str(seed),
            "--default.lanewidth", _f(p["lane_width_m"]), "-L", "1",
            "--plain-output-prefix", str(tmp / "grid"), "--no-warnings", "true",
        ],
        tmp,
    )  # fmt: skip
    nodes = ET.parse(tmp / "grid.nod.xml").getroot().findall("node")
    edges = ET.parse(tmp / "grid.edg.xml").getroot().findall("edge")
    idx = {n.get("id"): _grid_index(n.get("id"), nx, ny) for n in nodes}
    plain = _Plain()
    w = p["lane_width_m"]

    def arterial(frm: str, to: str) -> bool:
        (c0, r0), (c1, r1) = idx[frm], idx[to]
        return (r0 == r1 == p["arterial_row"]) or (c0 == c1 == p["arterial_col"])

    road_len = 0.0
    pos = {n.get("id"): (float(n.get("x")), float(n.get("y"))) for n in nodes}
    for e in edges:
        frm, to = e.get("from"), e.get("to")
        horizontal = idx[frm][1] == idx[to][1]
        if arterial(frm, to):
            lanes, speed, prio = p["lanes_arterial"], p["speed_arterial_mps"], 3
        else:
            lanes, speed, prio = p["lanes_local"], p["speed_local_mps"], 2 if horizontal else 1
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
        on_row, on_col = r == p["arterial_row"], c == p["arterial_col"]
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


def _build_roundabout(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    arms = int(rng.integers(3, 6))
    lanes = int(rng.integers(1, 3))
    w = _r(rng.uniform(3.2, 3.6))
    radius = _r(rng.uniform(14.0, 22.0) + (3.0 if lanes == 2 else 0.0) + (2.0 if arms == 5 else 0.0), 1)
    base = float(rng.uniform(0, 2 * math.pi))
    jitter = rng.uniform(-0.25, 0.25, arms) * (2 * math.pi / arms)
    angles = [(base + 2 * math.pi * i / arms + float(jitter[i])) % (2 * math.pi) for i in range(arms)]
    angles.sort()
    lengths = [_r(v, 1) for v in rng.uniform(100, 200, arms)]
    p = {
        "arms": arms,
        "lanes": lanes,
        "ring_lanes": lanes,
        "lane_width_m": w,
        "ring_radius_m": radius,
        "arm_angles_deg": [_r(math.degrees(a), 1) for a in angles],
        "arm_lengths_m": lengths,
        "speed_approach_mps": float(rng.choice([11.11, 13.89])),
        "speed_ring_mps": _r(rng.uniform(7.0, 9.0)),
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
            f"ring{i}", ring_nodes[i], ring_nodes[(i + 1) % arms], lanes, p["speed_ring_mps"], w, 3, shape=pts
        )
        ring_edges.append(eid)
    road = 2 * math.pi * radius
    for i, (a, length) in enumerate(zip(angles, lengths, strict=True)):
        reach = radius + lanes * w + 2.0 + length  # arm length counted from the ring's outer kerb
        far = plain.node(f"a{i}", (reach * math.cos(a), reach * math.sin(a)))
        plain.edge(f"in{i}", far, ring_nodes[i], lanes, p["speed_approach_mps"], w, 2)
        plain.edge(f"out{i}", ring_nodes[i], far, lanes, p["speed_approach_mps"], w, 2)
        road += length
    plain.roundabouts.append({"nodes": " ".join(ring_nodes), "edges": " ".join(ring_edges)})
    p["road_km"] = _r(road / 1000.0, 3)
    args = plain.write(tmp) + _netconvert_common(seed, w, city=True) + ["--roundabouts.guess", "true"]
    return p, args


# ---- rural


def _build_rural(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    length = _r(rng.uniform(1000, 3000), 1)
    r_lo = _r(rng.uniform(60, 150), 1)
    r_hi = _r(rng.uniform(250, 600), 1)
    w = _r(rng.uniform(3.2, 3.6))
    speed = _r(rng.uniform(22.2, 25.0))
    heading0 = float(rng.uniform(-math.pi, math.pi))
    align = _Alignment(
        rng, length, radius=(r_lo, r_hi), turn_deg=(15, 90), tangent=(80, 400), spiral=(30, 80),
        max_dev_deg=75, heading0=heading0,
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
        "heading0_deg": _r(math.degrees(heading0), 1),
    }
    from shapely.geometry import LineString, Point

    main_line = LineString(align.point(align.s[::5]))
    sides = []
    for _ in range(n_side):
        s_j = float(rng.uniform(0.2, 0.8) * length)
        side_len = float(rng.uniform(150, 400))
        side = 1.0 if rng.random() < 0.5 else -1.0
        ang = math.radians(float(rng.uniform(65, 115)))
        jtype = _pick(rng, {"priority_stop": 0.6, "priority": 0.4})
        side_speed = float(rng.choice([13.89, 16.67]))
        if any(abs(s_j - o["s_m"]) < 300 for o in sides):
            continue
        j = align.point(s_j)
        h = float(np.interp(s_j, align.s, align.heading))
        for sgn in (side, -side):  # try the drawn side, then the other one
            d = h - sgn * ang  # sgn > 0: to the right of the direction of travel
            end = j + side_len * np.array([math.cos(d), math.sin(d)])
            seg = LineString([j + 30 * np.array([math.cos(d), math.sin(d)]), end])
            clear = seg.distance(main_line) > 25 and Point(end).distance(main_line) > 60
            if clear and all(seg.distance(o["line"]) > 40 for o in sides):
                sides.append({"s_m": s_j, "end": end, "type": jtype, "speed": side_speed, "line": seg,
                              "side": "right" if sgn > 0 else "left", "length": side_len})  # fmt: skip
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


def _build_highway(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    length = _r(rng.uniform(2500, 4000), 1)
    lanes = int(rng.integers(2, 5))
    w = _r(rng.uniform(3.4, 3.7))
    gap = _r(rng.uniform(4.0, 12.0))
    speed = float(rng.choice([27.78, 30.56, 33.33]))
    ramp_speed = _r(rng.uniform(16.7, 22.2))
    heading0 = float(rng.uniform(-math.pi, math.pi))
    align = _Alignment(
        rng, length, radius=(800, 3000), turn_deg=(5, 25), tangent=(300, 1200), spiral=(100, 250),
        max_dev_deg=40, heading0=heading0, ds=2.0,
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
        "heading0_deg": _r(math.degrees(heading0), 1),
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
        t_on = float(rng.uniform(0.15, 0.35) * length)
        acc = float(rng.uniform(150, 300))
        t_off = float(rng.uniform(0.6, 0.85) * length)
        dec = float(rng.uniform(100, 200))
        lr_on, lr_off = float(rng.uniform(250, 400)), float(rng.uniform(250, 400))
        lr_on = min(lr_on, t_on - 50)
        lr_off = min(lr_off, length - t_off - 50)
        off_on, off_off = float(rng.uniform(40, 80)), float(rng.uniform(40, 80))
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


def _build_tjunction(rng: np.random.Generator, seed: int, tmp: Path) -> tuple[dict, list[str]]:
    k = int(rng.integers(1, 4))
    lanes = int(rng.integers(1, 3))
    w = _r(rng.uniform(3.2, 3.6))
    heading = float(rng.uniform(-math.pi, math.pi))
    seg = [_r(v, 1) for v in rng.uniform(100, 200, k + 1)]
    minor_len = [_r(v, 1) for v in rng.uniform(100, 200, k)]
    sides = [str(rng.choice(["left", "right"])) for _ in range(k)]
    angles = [_r(v, 1) for v in rng.uniform(75, 105, k)]
    jtypes = [_pick(rng, {"priority_stop": 0.45, "traffic_light": 0.35, "priority": 0.2}) for _ in range(k)]
    minor_lanes = [int(rng.integers(1, lanes + 1)) for _ in range(k)]
    p = {
        "junctions": k,
        "lanes_main": lanes,
        "lanes_minor": minor_lanes,
        "lane_width_m": w,
        "main_segments_m": seg,
        "minor_lengths_m": minor_len,
        "minor_sides": sides,
        "minor_angles_deg": angles,
        "junction_types": jtypes,
        "speed_main_mps": float(rng.choice([13.89, 16.67])),
        "speed_minor_mps": 11.11,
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
        plain.edge(f"main{i}", names[i], names[i + 1], lanes, p["speed_main_mps"], w, 3)
        plain.edge(f"main{i}r", names[i + 1], names[i], lanes, p["speed_main_mps"], w, 3)
    for i in range(k):
        a = math.radians(angles[i]) * (1.0 if sides[i] == "left" else -1.0)
        d = np.array([math.cos(heading + a), math.sin(heading + a)])
        far = plain.node(f"e{i}", dist[i + 1] * u + minor_len[i] * d)
        plain.edge(f"minor{i}in", far, f"t{i}", minor_lanes[i], p["speed_minor_mps"], w, 1)
        plain.edge(f"minor{i}out", f"t{i}", far, minor_lanes[i], p["speed_minor_mps"], w, 1)
    args = plain.write(tmp) + _netconvert_common(seed, w, city=True)
    return p, args


_BUILDERS = {
    "grid": _build_grid,
    "roundabout": _build_roundabout,
    "rural": _build_rural,
    "highway": _build_highway,
    "tjunction": _build_tjunction,
}


def _check_family(family: str) -> None:
    if family not in FAMILIES:
        raise InputError(f"unknown network family '{family}'; expected one of {', '.join(FAMILIES)}")


def build_network(family: str, seed: int, workdir: Path) -> Network:
    """Build the network of `family` drawn from `seed` as `workdir/<family>_<seed>.net.xml`.

    The parameters drawn (sizes, lanes, widths, speeds, junction types, ...) are returned in
    `Network.params` (plain JSON types). `workdir` is created if missing; only the final
    .net.xml is left in it (see the module docstring for atomicity). InputError for an unknown
    family or when a SUMO tool fails.
    """
    _check_family(family)
    seed = int(seed)
    if seed < 0:
        raise InputError(f"network seed must be non-negative, got {seed}")
    workdir = Path(workdir)
    final = workdir / f"{family}_{seed}.net.xml"
    rng = np.random.default_rng([seed, FAMILIES.index(family)])
    tool_seed = seed % (2**31 - 1)
    with _Scratch(workdir, f"{family}_{seed}") as tmp:
        params, args = _BUILDERS[family](rng, tool_seed, tmp)
        out = tmp / "net.xml"
        _run_tool("netconvert", [sumo_binary("netconvert"), *args, "--output-file", str(out)], tmp)
        _finalize(out, final, f"ecd synth network: family={family} seed={seed}, SUMO netconvert")
    return Network(
        family=family,
        seed=seed,
        net_path=final,
        params=params,
        has_sidewalks=family in CITY_FAMILIES,
        highway=family == "highway",
    )


# --------------------------------------------------------------------------------------------
# Demand


@dataclass(frozen=True)
class Demand:
    """Traffic demand for one network.

    route_files:      trip/person files for `sumo -r` (comma-joined), one per class and role:
                      `*.car.rou.xml` (passenger cars, type distribution "car") and
                      `*.heavy.rou.xml` (trucks and buses, distribution "heavy") entering over
                      the whole run; `*.init.rou.xml` (all motor classes, distribution "mix":
                      vehicles already on the roads at t = 0); for city families also
                      `*.bike.rou.xml` (type "bicycle") and `*.ped.rou.xml` (persons of type
                      "ped"; a burst in the first seconds, then a steady rate).
    additional_files: the vType file for `sumo -a` (the trips refer to its types and type
                      distributions, so it must be loaded with them; it is not a route file).
    params:           the demand parameters drawn from the seed (rates in vehicles per hour).
    """

    route_files: list[Path]
    additional_files: list[Path]
    params: dict


# Vehicle types. Sizes in metres; lane changes: SUMO's continuous lane change takes the
# caller's --lanechange.duration; the lc* attributes make drivers change lanes for their route
# early (lcStrategic), for speed (lcSpeedGain) and keep right (lcKeepRight). `impatience`: a
# driver waiting at a stop sign accepts shorter gaps as the wait grows, so a busy major road
# cannot hold a minor approach forever (SUMO runs with --time-to-teleport -1).
_LC = 'lcStrategic="1.0" lcCooperative="1.0" lcSpeedGain="1.0" lcKeepRight="1.0" lcAssertive="1.0" impatience="0.5"'
# Krauss (SUMO's default car-following model) with mild driver imperfection (sigma).
_CF = 'carFollowModel="Krauss" sigma="0.2"'
_CAR = f'vClass="passenger" {_CF} accel="2.6" decel="4.5" emergencyDecel="9.0" tau="1.2" minGap="2.5"'
_TRUCK = f'{_CF} decel="4.0" emergencyDecel="7.0" tau="1.5" minGap="3.0"'
_CAR_TYPES = (  # id, length, width, height, probability
    ("car_compact", 4.10, 1.75, 1.45, 0.30),
    ("car_sedan", 4.70, 1.83, 1.45, 0.40),
    ("car_suv", 4.90, 1.95, 1.75, 0.20),
    ("car_van", 5.30, 2.00, 1.95, 0.10),
)


_HEAVY_TYPES = (  # id, vClass, accel, length, width, height, share within its class
    ("truck_box", "truck", 1.3, 10.00, 2.50, 3.40, 0.6),
    ("truck_semi", "truck", 1.0, 12.00, 2.55, 3.80, 0.4),
    ("bus", "bus", 1.2, 12.00, 2.55, 3.10, 1.0),
)


def _vtypes_xml(family: str, truck_share: float, bus_share: float) -> str:
    """vTypes and the distributions the trips refer to: "car", "heavy" (trucks and buses) and
    "mix" (all motor vehicles in their traffic shares, for the initial population)."""
    heavy = truck_share + bus_share
    lines = ["<additional>", '    <vTypeDistribution id="car">']
    mix_ids, mix_p = [], []
    for vid, length, width, height, prob in _CAR_TYPES:
        lines.append(
            f'        <vType id="{vid}" {_CAR} length="{length:.2f}" width="{width:.2f}" height="{height:.2f}"'
            f' maxSpeed="50.0" speedFactor="normc(1.00,0.10,0.75,1.30)" {_LC} latAlignment="center"'
            f' probability="{prob:.4f}"/>'
        )
        mix_ids.append(vid)
        mix_p.append(prob * (1 - heavy))
    lines += ["    </vTypeDistribution>", '    <vTypeDistribution id="heavy">']
    for vid, vclass, accel, length, width, height, share in _HEAVY_TYPES:
        p_class = share * (truck_share if vclass == "truck" else bus_share)
        lines.append(
            f'        <vType id="{vid}" vClass="{vclass}" {_TRUCK} accel="{accel:.1f}" length="{length:.2f}"'
            f' width="{width:.2f}" height="{height:.2f}" maxSpeed="25.0" speedFactor="normc(0.95,0.05,0.80,1.10)"'
            f' {_LC} latAlignment="center" probability="{p_class / heavy:.4f}"/>'
        )
        mix_ids.append(vid)
        mix_p.append(p_class)
    lines.append("    </vTypeDistribution>")
    lines.append(
        f'    <vTypeDistribution id="mix" vTypes="{" ".join(mix_ids)}"'
        f' probabilities="{" ".join(f"{v:.4f}" for v in mix_p)}"/>'
    )
    if family in CITY_FAMILIES:
        lines += [
            f'    <vType id="bicycle" vClass="bicycle" {_CF} accel="1.2" decel="3.0"'
            ' emergencyDecel="5.0" tau="1.0" minGap="1.0" length="1.70" width="0.60" height="1.70"'
            ' maxSpeed="6.5" speedFactor="normc(0.90,0.15,0.50,1.20)" lcStrategic="1.0" lcKeepRight="2.0"'
            ' impatience="0.5" latAlignment="right"/>',
            '    <vType id="ped" vClass="pedestrian" length="0.30" width="0.50" height="1.75" minGap="0.25"'
            ' maxSpeed="2.0" speedFactor="normc(1.00,0.12,0.60,1.40)"/>',
        ]
    lines.append("</additional>")
    return "\n".join(lines) + "\n"


# Demand ranges per family: motor vehicles per hour per lane of each entering road (per road for
# roundabouts, whose capacity is set by the ring more than by the approach lanes), share of
# trucks and buses, share of departures inside the network (city: parking, side streets),
# bicycles per hour per entering road, pedestrians per hour per km of road.
_DEMAND = {
    "grid": {"q": (40, 110), "truck": (0.03, 0.08), "bus": (0.01, 0.03), "inner": (0.1, 0.25),
             "bike": (10, 40), "ped": (100, 300)},
    "roundabout": {"q": (120, 280), "per_road": True, "truck": (0.03, 0.08), "bus": (0.01, 0.03), "inner": (0.0, 0.1),
                   "bike": (10, 40), "ped": (100, 300)},
    "rural": {"q": (150, 400), "truck": (0.08, 0.15), "bus": (0.005, 0.02), "inner": (0.0, 0.0)},
    "highway": {"q": (500, 1100), "truck": (0.10, 0.20), "bus": (0.005, 0.02), "inner": (0.0, 0.0)},
    "tjunction": {"q": (80, 200), "truck": (0.03, 0.08), "bus": (0.01, 0.03), "inner": (0.05, 0.2),
                  "bike": (10, 40), "ped": (100, 300)},
}  # fmt: skip


def _count_trips(path: Path) -> int:
    data = path.read_bytes() if path.is_file() else b""
    return data.count(b"<trip ") + data.count(b"<person ")


def _write_weights(path: Path, weights: dict[str, float]) -> None:
    rows = "".join(f'        <edge id="{eid}" value="{w:.4f}"/>\n' for eid, w in weights.items() if w > 0)
    path.write_text(f'<edgedata>\n    <interval id="w" begin="0" end="1e9">\n{rows}    </interval>\n</edgedata>\n')


def build_demand(net: Network, seed: int, duration_s: float, workdir: Path) -> Demand:
    """Write the vType file and the trip files for `net` (departures in [0, duration_s)).

    Files are `workdir/<family>_<netseed>.d<seed>.*.xml`; see `Demand` for which goes to
    `sumo -r` and which to `-a`. Motor vehicles enter at the network's open ends (weighted by
    lanes and road priority; city families also start and end some trips inside, like cars
    leaving a parking spot) with randomised (binomial) departure times, plus an initial
    population already on the roads at t = 0 so the network is not empty at the start.
    Bicycles (city families) start and end anywhere; pedestrians walk between random sidewalk
    positions. Trips are validated for connectivity (`randomTrips.py --validate`), SUMO routes
    them at departure. InputError if a tool fails.
    """
    import sumolib

    _check_family(net.family)
    if not duration_s > 0:
        raise InputError(f"demand duration must be positive, got {duration_s}")
    seed = int(seed)
    workdir = Path(workdir)
    rng = np.random.default_rng([seed, FAMILIES.index(net.family), 7])
    spec = _DEMAND[net.family]
    city = net.family in CITY_FAMILIES
    q = float(rng.uniform(*spec["q"]))
    truck_share = float(rng.uniform(*spec["truck"]))
    bus_share = float(rng.uniform(*spec["bus"]))
    inner = float(rng.uniform(*spec["inner"]))
    bike_q = float(rng.uniform(*spec["bike"])) if city else 0.0
    ped_q = float(rng.uniform(*spec["ped"])) if city else 0.0

    try:
        road = sumolib.net.readNet(str(net.net_path))
    except Exception as exc:  # sumolib raises the XML parser's or OS errors
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(f"cannot read SUMO network {net.net_path}: {first}") from None
    src, dst, fill = {}, {}, {}
    inner_src, inner_dst = {}, {}
    entry_lanes = 0
    lane_km = 0.0
    speed_sum = 0.0
    bike_src: dict[str, float] = {}
    bike_dst: dict[str, float] = {}
    for e in road.getEdges():
        if e.allows("bicycle"):  # start where one can ride on, end where one can come from
            km = e.getLength() / 1000.0
            if e.getOutgoing():
                bike_src[e.getID()] = km + (0.0 if e.getIncoming() else 0.3)
            if e.getIncoming():
                bike_dst[e.getID()] = km + (0.0 if e.getOutgoing() else 0.3)
        if not e.allows("passenger"):
            continue
        lanes = sum(1 for ln in e.getLanes() if ln.allows("passenger"))
        w = lanes * max(1, e.getPriority())
        km = e.getLength() / 1000.0
        lane_km += lanes * km
        speed_sum += lanes * km * e.getSpeed()
        entry, exit_ = not e.getIncoming(), not e.getOutgoing()
        if not (city and exit_):  # a city's short exit stubs fill from the flow within seconds
            fill[e.getID()] = lanes * km
        if entry:
            src[e.getID()] = w
            entry_lanes += 1 if spec.get("per_road") else lanes
        if exit_:
            dst[e.getID()] = w
        if not entry and not exit_:  # inner roads: trips from and to parking, side streets
            inner_src[e.getID()] = inner_dst[e.getID()] = w * km * 10
    if not src or not dst:
        raise InputError(f"network {net.net_path} has no open road ends to send traffic in and out")
    n_entries = len(src)
    for base, extra in ((src, inner_src), (dst, inner_dst)):
        total, extra_total = sum(base.values()), sum(extra.values())
        if inner > 0 and extra_total > 0:
            scale = inner / (1 - inner) * total / extra_total
            base.update({k: v * scale for k, v in extra.items()})

    rate = q * entry_lanes / (1 - inner)  # motor vehicles per hour entering or starting inside
    mean_speed = speed_sum / lane_km
    # Initial population: the density of free-flowing traffic at this flow (more in a city, with
    # queues at junctions), vehicles per km of lane.
    density = q / (mean_speed * 3.6 * 0.8) * (1.5 if city else 1.0)
    n_init = max(1, round(density * lane_km))
    params = {
        "entry_flow_vph": _r(q, 1),
        "entry_flow_per": "road" if spec.get("per_road") else "lane",
        "truck_share": _r(truck_share, 3),
        "bus_share": _r(bus_share, 3),
        "inner_share": _r(inner, 3),
        "motor_vph": _r(rate, 1),
        "initial_vehicles": n_init,
        "bike_per_entry_vph": _r(bike_q, 1),
        "ped_per_km_vph": _r(ped_q, 1),
        "duration_s": float(duration_s),
    }
    stem = f"{net.family}_{net.seed}.d{seed}"
    tool = str(sumo_home() / "tools" / "randomTrips.py")
    py = sys.executable
    with _Scratch(workdir, stem) as tmp:
        vtypes = tmp / "vtypes.add.xml"
        vtypes.write_text(_vtypes_xml(net.family, truck_share, bus_share))
        _write_weights(tmp / "flow.src.xml", src)
        _write_weights(tmp / "flow.dst.xml", dst)
        _write_weights(tmp / "init.src.xml", fill)
        _write_weights(tmp / "init.dst.xml", dst)
        if city:  # bicycles start and end anywhere (length-weighted), a little more at the open ends
            _write_weights(tmp / "bike.src.xml", bike_src)
            _write_weights(tmp / "bike.dst.xml", bike_dst)
        end = f"{float(duration_s):.2f}"
        specs: list[tuple[str, list[str], str | None, str]] = []  # name, options, vclass, trip attributes
        sub = np.random.SeedSequence([seed, FAMILIES.index(net.family)]).generate_state(8)

        def trips(name: str, extra: list[str], *, vclass: str | None, attrs: str) -> None:
            specs.append((name, extra, vclass, attrs))

        def job(k: int, attempt: int = 0) -> tuple[str, list[str]]:
            name, extra, vclass, attrs = specs[k]
            tool_seed = (int(sub[k]) + 7919 * attempt) % (2**31 - 1)
            args = [
                py, tool, "-n", str(net.net_path), "-a", str(vtypes), "-o", f"{name}.rou.xml",
                "-r", f"{name}.routes.xml", "--prefix", f"{name}.", "--seed", str(tool_seed), "--validate",
                "--threads", "1", "--trip-attributes", attrs, *extra,
            ]  # fmt: skip
            if vclass is not None:
                args += ["--vclass", vclass]
            return f"randomTrips.py ({name})", args

        def period(vph: float) -> str:
            return f"{3600.0 / max(vph, 1e-3):.4f}"

        flow = ["--weights-prefix", "flow", "-b", "0", "-e", end, "--binomial", "20"]
        motor_attrs = 'departLane="best" departSpeed="max"'
        heavy_share = truck_share + bus_share
        trips("car", [*flow, "-p", period(rate * (1 - heavy_share))], vclass="passenger",
              attrs=f'type="car" {motor_attrs}')  # fmt: skip
        trips("heavy", [*flow, "-p", period(rate * heavy_share)], vclass="truck",
              attrs=f'type="heavy" {motor_attrs}')  # fmt: skip
        trips("init", ["--weights-prefix", "init", "-b", "0", "-e", "1", "-p", f"{1.0 / n_init:.6f}"],
              vclass="passenger", attrs=f'type="mix" {motor_attrs} departPos="random_free"')  # fmt: skip
        if city:
            # --random-depart: exactly ceil(duration / period) bicycles at uniform random times
            bike_vph = bike_q * max(4, n_entries)
            trips("bike", ["--weights-prefix", "bike", "-b", "0", "-e", end, "--random-depart",
                           "-p", period(bike_vph)], vclass="bicycle",
                  attrs='type="bicycle" departLane="best" departSpeed="max" departPos="random_free"')  # fmt: skip
            km = max(1.5, float(net.params.get("road_km", lane_km)))
            ped_vph = ped_q * km
            # One file: in the first interval of about 5 s exactly `per_s` walkers start each second
            # (about 200 s worth of walkers already on the sidewalks), then a steady rate drawn
            # per second (--binomial).
            n_int = max(1, math.ceil(float(duration_s) / 5.0))
            interval = float(duration_s) / n_int
            per_s = max(1, math.ceil(max(5.0, ped_vph * 200.0 / 3600.0) / interval))
            periods = [f"{1.0 / per_s:.6f}"] + [period(ped_vph)] * (n_int - 1)
            trips("ped", ["--pedestrians", "-l", "--max-distance", "500", "--random-departpos",
                          "--random-arrivalpos", "-b", "0", "-e", end, "--binomial", str(per_s), "-p", *periods],
                  vclass=None, attrs='type="ped"')  # fmt: skip
        _run_parallel([job(k) for k in range(len(specs))], tmp)
        for k, (name, *_rest) in enumerate(specs):
            # A tiny network can leave a class with no valid trip (e.g. every drawn bicycle trip
            # needs a U-turn); draw again with another seed, up to three times.
            for attempt in range(1, 4):
                if name == "heavy" or _count_trips(tmp / f"{name}.rou.xml") > 0:
                    break
                _run_parallel([job(k, attempt)], tmp)
        finals = []
        note = f"ecd synth demand: family={net.family} net_seed={net.seed} seed={seed}, SUMO randomTrips.py"
        for name, *_rest in specs:
            out = tmp / f"{name}.rou.xml"
            if not out.is_file():
                raise InputError(f"randomTrips.py wrote no {out.name} for {net.net_path}")
            final = workdir / f"{stem}.{name}.rou.xml"
            _finalize(out, final, note)
            finals.append(final)
        vt_final = workdir / f"{stem}.vtypes.add.xml"
        _finalize(vtypes, vt_final, note)
    return Demand(route_files=finals, additional_files=[vt_final], params=params)
