"""SUMO network -> WOMD roadgraph: geometry, types, orientation, crop, signals, determinism.

Every network is generated here with netgenerate/netconvert into a temporary folder; the
expectations come from the SUMO lane shapes (via sumolib), shapely and hand-computed geometry.
"""

from __future__ import annotations

import itertools
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
import sumolib
from shapely.geometry import LineString, MultiLineString, Point, Polygon

from pipeline.synth.roadgraph import (
    SignalLane,
    SynthRoadgraph,
    build_roadgraph,
    signal_lanes,
    womd_signal_state,
)
from sim.errors import UserError

BIN = Path(sys.executable).parent
SPACING = 0.5
LANE_WIDTH = 3.2  # SUMO's default lane width


def _tool(name: str) -> str:
    path = BIN / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    if found is None:
        pytest.skip(f"SUMO tool {name} not installed")
    return found


def _run(args: list[str]) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True)


def _plain_net(folder: Path, name: str, nodes: str, edges: str, *extra: str) -> Path:
    """netconvert a plain-XML network (nodes and edges given as XML element text)."""
    nod = folder / f"{name}.nod.xml"
    edg = folder / f"{name}.edg.xml"
    nod.write_text(f"<nodes>{nodes}</nodes>\n")
    edg.write_text(f"<edges>{edges}</edges>\n")
    out = folder / f"{name}.net.xml"
    _run([_tool("netconvert"), "-n", str(nod), "-e", str(edg), "-o", str(out), *extra])
    return out


@pytest.fixture(scope="module")
def nets(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("nets")
    grid = folder / "grid.net.xml"
    _run(
        [
            _tool("netgenerate"),
            "--grid",
            "--grid.number",
            "3",
            "--grid.length",
            "100",
            "-L",
            "2",
            "--tls.guess",
            "--sidewalks.guess",
            "--crossings.guess",
            "--seed",
            "1",
            "-o",
            str(grid),
        ]
    )
    road_nodes = '<node id="A" x="0" y="0"/><node id="B" x="200" y="0"/>'
    out = {"grid": grid}
    for name, speed in (("road", 13.89), ("rural", 25.0)):
        out[name] = _plain_net(
            folder,
            name,
            road_nodes,
            f'<edge id="AB" from="A" to="B" numLanes="1" speed="{speed}"/>'
            f'<edge id="BA" from="B" to="A" numLanes="1" speed="{speed}"/>',
            "--no-turnarounds",
        )
    out["highway"] = _plain_net(
        folder,
        "highway",
        '<node id="a" x="0" y="0"/><node id="b" x="300" y="0"/>'
        '<node id="c" x="300" y="10"/><node id="d" x="0" y="10"/>',
        '<edge id="east" from="a" to="b" numLanes="3" speed="33"/>'
        '<edge id="west" from="c" to="d" numLanes="3" speed="33"/>',
    )
    # Two same-direction one-way roads 10 m apart: a gap, but no opposite traffic, so no median.
    out["parallel"] = _plain_net(
        folder,
        "parallel",
        '<node id="a" x="0" y="0"/><node id="b" x="300" y="0"/>'
        '<node id="c" x="0" y="10"/><node id="d" x="300" y="10"/>',
        '<edge id="low" from="a" to="b" numLanes="1"/><edge id="high" from="c" to="d" numLanes="1"/>',
    )
    arms = {"N": (0, 100), "S": (0, -100), "E": (100, 0), "W": (-100, 0)}
    arm_nodes = "".join(f'<node id="{k}" x="{x}" y="{y}"/>' for k, (x, y) in arms.items())
    arm_edges = "".join(
        f'<edge id="{k}C" from="{k}" to="C" numLanes="1"/><edge id="C{k}" from="C" to="{k}" numLanes="1"/>'
        for k in arms
    )
    out["allway"] = _plain_net(folder, "allway", '<node id="C" x="0" y="0" type="allway_stop"/>' + arm_nodes, arm_edges)
    # T junction: the east-west main road has priority, the minor road from the south must stop.
    t_nodes = (
        '<node id="C" x="0" y="0" type="priority_stop"/><node id="E" x="100" y="0"/>'
        '<node id="W" x="-100" y="0"/><node id="S" x="0" y="-100"/>'
    )
    t_edges = "".join(
        f'<edge id="{a}{b}" from="{a}" to="{b}" numLanes="1" priority="{prio}"/>'
        for a, b, prio in (("W", "C", 3), ("C", "W", 3), ("E", "C", 3), ("C", "E", 3), ("S", "C", 1), ("C", "S", 1))
    )
    out["tee"] = _plain_net(folder, "tee", t_nodes, t_edges)
    # One edge with a bicycle-only lane on the right of a car lane.
    out["bike"] = _plain_net(
        folder,
        "bike",
        road_nodes,
        '<edge id="AB" from="A" to="B" numLanes="2"><lane index="0" allow="bicycle" width="1.5"/></edge>',
        "--no-turnarounds",
    )
    return out


@pytest.fixture(scope="module")
def grid_rg(nets) -> SynthRoadgraph:
    return build_roadgraph(nets["grid"], highway=False, spacing=SPACING)


def _net(path: Path):
    return sumolib.net.readNet(str(path), withInternal=True)


def _polylines(rg: SynthRoadgraph, types=None):
    """(type, xyz, dir) per polyline, in id order."""
    out = []
    for pid in range(rg.num_polylines):
        m = rg.id == pid
        t = int(rg.type[m][0])
        if types is None or t in types:
            out.append((t, rg.xyz[m].astype(np.float64), rg.dir[m].astype(np.float64)))
    return out


def _vehicle_lanes(net, *, internal: bool = True):
    lanes = []
    for edge in net.getEdges(withInternal=True):
        if edge.getFunction() not in (("", "internal") if internal else ("",)):
            continue
        for lane in edge.getLanes():
            allowed = lane.getPermissions()
            if {"passenger", "bicycle"} & allowed:
                lanes.append(lane)
    return lanes


# ----------------------------------------------------------------------------------------------
# Geometry of the samples


def test_ids_are_contiguous_runs(grid_rg):
    ids = grid_rg.id
    assert ids[0] == 0
    assert set(np.diff(ids).tolist()) <= {0, 1}
    assert grid_rg.xyz.dtype == np.float32 and grid_rg.dir.dtype == np.float32
    assert grid_rg.type.dtype == np.int64 and grid_rg.id.dtype == np.int64
    assert grid_rg.xyz.shape == grid_rg.dir.shape == (len(ids), 3)
    assert np.all(grid_rg.xyz[:, 2] == 0)


def test_point_spacing_and_dir(grid_rg):
    for _t, xyz, d in _polylines(grid_rg):
        step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
        assert np.all(step <= SPACING + 1e-6)
        assert np.all(step > 0)
        assert np.all(d[-1] == 0)
        expect = np.diff(xyz, axis=0) / step[:, None]
        np.testing.assert_allclose(d[:-1], expect, atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(d[:-1], axis=1), 1.0, atol=1e-6)


def _find_polyline(polys, shape: np.ndarray):
    """The polyline whose end points are the lane shape's end points."""
    for t, xyz, _d in polys:
        if np.allclose(xyz[0, :2], shape[0], atol=1e-3) and np.allclose(xyz[-1, :2], shape[-1], atol=1e-3):
            return t, xyz
    raise AssertionError(f"no polyline from {shape[0]} to {shape[-1]}")


def test_lane_lengths_and_types_grid(nets, grid_rg):
    net = _net(nets["grid"])
    centres = _polylines(grid_rg, {1, 2, 3})
    normal = _vehicle_lanes(net, internal=False)
    assert len(normal) == 24 * 2  # 24 directed edges of a 3x3 grid, 2 car lanes each
    for lane in normal:
        t, xyz = _find_polyline(centres, np.asarray(lane.getShape()))
        assert t == 2
        length = float(np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1).sum())
        assert length == pytest.approx(lane.getLength(), rel=0.01)
    # Internal (junction) lanes of vehicle connections are lane centres too; sidewalks are not.
    n_lanes = len(_vehicle_lanes(net))
    assert len(centres) == n_lanes
    assert np.all(np.isin(grid_rg.type, [2, 6, 12, 15, 18]))


def test_lane_centre_points_lie_on_sumo_lanes(nets, grid_rg):
    net = _net(nets["grid"])
    lanes = MultiLineString([lane.getShape() for lane in _vehicle_lanes(net)])
    sidewalks = MultiLineString(
        [
            lane.getShape()
            for e in net.getEdges(withInternal=False)
            for lane in e.getLanes()
            if lane.getPermissions() == {"pedestrian"}
        ]
    )
    pts = shapely.points(grid_rg.xyz[grid_rg.type == 2, :2])
    assert shapely.distance(pts, lanes).max() < 1e-3
    assert shapely.distance(pts, sidewalks).min() > 0.5


def test_highway_lane_type(nets):
    rg = build_roadgraph(nets["highway"], highway=True)
    assert set(np.unique(rg.type).tolist()) == {1, 6, 15, 16}
    # Three lanes per carriageway: two broken white lines each, 3.2 m apart, between the lanes.
    lines = _polylines(rg, {6})
    ys = sorted(round(float(xyz[0, 1]), 3) for _t, xyz, _d in lines)
    assert ys == [-6.4, -3.2, 13.2, 16.4]
    as_city = build_roadgraph(nets["highway"], highway=False)
    assert np.array_equal(np.where(rg.type == 1, 2, rg.type), as_city.type)


def test_bike_lane(nets):
    rg = build_roadgraph(nets["bike"], highway=False)
    net = _net(nets["bike"])
    bike = net.getLane("AB_0")
    car = net.getLane("AB_1")
    assert bike.getPermissions() == {"bicycle"}
    bike_pts = rg.xyz[rg.type == 3, :2]
    assert len(bike_pts) > 0
    assert shapely.distance(shapely.points(bike_pts), LineString(bike.getShape())).max() < 1e-3
    car_pts = rg.xyz[rg.type == 2, :2]
    assert shapely.distance(shapely.points(car_pts), LineString(car.getShape())).max() < 1e-3
    # A solid white line separates the bike lane from the car lane, on their shared boundary.
    (line,) = _polylines(rg, {7})
    line_pts = shapely.points(line[1][:, :2])
    np.testing.assert_allclose(shapely.distance(line_pts, LineString(bike.getShape())), 0.75, atol=1e-3)
    np.testing.assert_allclose(shapely.distance(line_pts, LineString(car.getShape())), LANE_WIDTH / 2, atol=1e-3)
    # The bike lane is drivable area.
    assert rg.drivable.contains(Point(100.0, bike.getShape()[0][1]))


# ----------------------------------------------------------------------------------------------
# Road edges


def _straight_edge_points(rg: SynthRoadgraph):
    """Road-edge points whose previous point of the same polyline has the same dir (not a corner)."""
    m = np.isin(rg.type, [15, 16])
    same = np.zeros(len(rg.id), dtype=bool)
    same[1:] = (rg.id[1:] == rg.id[:-1]) & np.all(np.abs(rg.dir[1:] - rg.dir[:-1]) < 1e-3, axis=1)
    nonzero = np.abs(rg.dir).sum(axis=1) > 0
    return m & same & nonzero


@pytest.mark.parametrize("name", ["grid", "highway", "allway", "road", "tee"])
def test_road_edge_orientation(nets, name):
    rg = build_roadgraph(nets[name], highway=name == "highway")
    edge = np.isin(rg.type, [15, 16])
    assert edge.sum() > 100
    # Every road-edge point lies on the drivable boundary.
    pts = shapely.points(rg.xyz[edge, :2])
    assert shapely.distance(pts, rg.drivable.boundary).max() < 1e-3
    m = _straight_edge_points(rg)
    assert m.sum() > 0.8 * edge.sum()
    p = rg.xyz[m, :2].astype(np.float64)
    d = rg.dir[m, :2].astype(np.float64)
    left = np.column_stack([-d[:, 1], d[:, 0]])
    inside_left = shapely.contains_xy(rg.drivable, *(p + 0.3 * left).T)
    inside_right = shapely.contains_xy(rg.drivable, *(p - 0.3 * left).T)
    assert inside_left.all()
    assert not inside_right.any()
    # All road-edge polylines together trace the boundary: their length equals the boundary's.
    total = sum(
        float(np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1).sum()) for _t, xyz, _d in _polylines(rg, {15, 16})
    )
    assert total == pytest.approx(rg.drivable.boundary.length, rel=0.01)


def test_drivable_area_excludes_sidewalks(nets, grid_rg):
    net = _net(nets["grid"])
    drivable = grid_rg.drivable
    assert drivable.is_valid
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            shape = LineString(lane.getShape())
            mid = shape.interpolate(0.5, normalized=True)
            if edge.getFunction() == "walkingarea":
                poly = Polygon(lane.getShape())
                assert drivable.intersection(poly).area < 0.01 * poly.area
            elif edge.getFunction() == "" and lane.getPermissions() == {"pedestrian"}:
                assert not drivable.contains(mid)
            elif edge.getFunction() in ("", "crossing"):
                assert drivable.contains(mid)  # car lanes, and crossings lie on the road
    # Lanes are 3.2 m wide: the drivable area of each 2+2-lane road between junctions is 12.8 m wide.
    road = LineString([(40.0, 90.0), (40.0, 110.0)])
    assert road.intersection(drivable).length == pytest.approx(4 * LANE_WIDTH, abs=1e-3)


def test_divided_highway_median(nets):
    rg = build_roadgraph(nets["highway"], highway=True)
    xy = rg.xyz[:, :2].astype(np.float64)
    x, y = xy[:, 0], xy[:, 1]
    inner = (np.isclose(y, 0.0, atol=1e-3) | np.isclose(y, 10.0, atol=1e-3)) & (x > 2) & (x < 298)
    outer = (np.isclose(y, -9.6, atol=1e-3) | np.isclose(y, 19.6, atol=1e-3)) & (x > 2) & (x < 298)
    edge = np.isin(rg.type, [15, 16])
    assert (inner & edge).sum() > 1000 and (outer & edge).sum() > 1000
    assert np.all(rg.type[inner & edge] == 16)
    assert np.all(rg.type[outer & edge] == 15)
    # Medians only between the carriageways; the end caps are plain road edges.
    med = rg.type == 16
    assert np.all((y[med] > -1e-3) & (y[med] < 10 + 1e-3))
    caps = (
        edge
        & (np.isclose(x, 0.0, atol=1e-3) | np.isclose(x, 300.0, atol=1e-3))
        & (y > -9)
        & (y < 19)
        & (np.abs(y - 5) > 5.5)
    )
    assert caps.sum() > 10 and np.all(rg.type[caps] == 15)
    # Each median run is its own polyline, so a carriageway ring splits into several pieces.
    assert len(_polylines(rg, {16})) == 2
    # Both directions on one road with no gap have no median, nor have same-direction neighbours.
    assert not np.any(build_roadgraph(nets["road"], highway=False).type == 16)
    parallel = build_roadgraph(nets["parallel"], highway=False)
    py = parallel.xyz[:, 1]
    facing = np.isin(parallel.type, [15, 16]) & (np.isclose(py, 0.0, atol=1e-3) | np.isclose(py, 6.8, atol=1e-3))
    assert facing.sum() > 1000  # the two facing boundaries, 6.8 m apart
    assert np.all(parallel.type[facing] == 15)


def test_two_way_centre_line(nets):
    net = _net(nets["road"])
    ab = LineString(net.getLane("AB_0").getShape())
    ba = LineString(net.getLane("BA_0").getShape())
    for name, highway, expect in (("road", False, 12), ("rural", False, 9), ("rural", True, 12)):
        rg = build_roadgraph(nets[name], highway=highway)
        lines = _polylines(rg, {6, 7, 8, 9, 10, 11, 12, 13})
        assert [t for t, _xyz, _d in lines] == [expect]
        pts = shapely.points(lines[0][1][:, :2])
        np.testing.assert_allclose(shapely.distance(pts, ab), LANE_WIDTH / 2, atol=1e-3)
        np.testing.assert_allclose(shapely.distance(pts, ba), LANE_WIDTH / 2, atol=1e-3)
    # In the grid every two-way road has one yellow centre line and one white line per direction.
    grid = build_roadgraph(nets["grid"], highway=False)
    assert len(_polylines(grid, {12})) == 12
    assert len(_polylines(grid, {6})) == 24


def test_grid_lane_lines_on_lane_boundaries(nets, grid_rg):
    net = _net(nets["grid"])
    for _t, xyz, _d in _polylines(grid_rg, {6}):
        p = shapely.points(xyz[:, :2])
        dist = sorted(
            (float(shapely.distance(p, LineString(lane.getShape())).max()), lane.getID())
            for lane in _vehicle_lanes(net, internal=False)
        )
        # The two nearest lanes are the neighbours of this line, each half a lane width away.
        assert dist[0][0] == pytest.approx(LANE_WIDTH / 2, abs=1e-3)
        assert dist[1][0] == pytest.approx(LANE_WIDTH / 2, abs=1e-3)
        assert dist[0][1].rsplit("_", 1)[0] == dist[1][1].rsplit("_", 1)[0]


# ----------------------------------------------------------------------------------------------
# Crosswalks and stop signs


def test_crosswalks(nets, grid_rg):
    net = _net(nets["grid"])
    crossings = [
        lane for e in net.getEdges(withInternal=True) if e.getFunction() == "crossing" for lane in e.getLanes()
    ]
    walks = _polylines(grid_rg, {18})
    assert len(crossings) > 0 and len(walks) == len(crossings)
    polygons = []
    for _t, xyz, _d in walks:
        assert np.allclose(xyz[0], xyz[-1])  # closed
        polygons.append(Polygon(xyz[:-1, :2]))
    for lane in crossings:
        shape = LineString(lane.getShape())
        mid = shape.interpolate(0.5, normalized=True)
        (poly,) = [p for p in polygons if p.contains(mid)]
        assert poly.area == pytest.approx(shape.length * lane.getWidth(), rel=0.01)
        assert poly.is_valid and poly.exterior.is_ccw


def test_allway_stop_signs(nets):
    rg = build_roadgraph(nets["allway"], highway=False)
    net = _net(nets["allway"])
    incoming = [e for e in net.getNode("C").getIncoming() if e.getFunction() == ""]
    ends = sorted(tuple(np.round(lane.getShape()[-1], 3)) for e in incoming for lane in e.getLanes())
    assert len(ends) == 4
    signs = _polylines(rg, {17})
    assert all(len(xyz) == 1 and np.all(d == 0) for _t, xyz, d in signs)
    got = sorted(tuple(np.round(xyz[0, :2], 3)) for _t, xyz, _d in signs)
    assert got == ends


def test_priority_stop_signs_only_on_minor_road(nets):
    rg = build_roadgraph(nets["tee"], highway=False)
    net = _net(nets["tee"])
    (sign,) = _polylines(rg, {17})
    minor_end = np.asarray(net.getLane("SC_0").getShape()[-1])
    np.testing.assert_allclose(sign[1][0, :2], minor_end, atol=1e-3)
    assert all(c.getState() == "s" for c in net.getLane("SC_0").getOutgoing())
    # The city grid (traffic lights) and the plain road have no stop signs.
    assert not np.any(build_roadgraph(nets["road"], highway=False).type == 17)


# ----------------------------------------------------------------------------------------------
# Crop


def test_crop_grid(grid_rg):
    center, radius = (100.0, 100.0), 30.0
    rg = grid_rg.crop(center, radius)
    xy = rg.xyz[:, :2].astype(np.float64)
    assert len(xy) > 0
    assert np.all(np.hypot(xy[:, 0] - 100.0, xy[:, 1] - 100.0) <= radius + 1e-9)
    # Exactly the points of the full roadgraph inside the disc, with their types.
    full = grid_rg.xyz[:, :2].astype(np.float64)
    inside = np.hypot(full[:, 0] - 100.0, full[:, 1] - 100.0) <= radius
    assert np.array_equal(rg.xyz, grid_rg.xyz[inside])
    assert np.array_equal(rg.type, grid_rg.type[inside])
    assert rg.id[0] == 0 and set(np.diff(rg.id).tolist()) <= {0, 1}
    assert rg.num_polylines == len(np.unique(rg.id))
    for _t, xyz, d in _polylines(rg):
        step = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
        assert np.all(step <= SPACING + 1e-6)
        assert np.all(d[-1] == 0)
        if len(xyz) > 1:
            np.testing.assert_allclose(d[:-1], np.diff(xyz, axis=0) / step[:, None], atol=1e-5)
    corners = shapely.get_coordinates(rg.drivable)
    assert np.all(np.hypot(corners[:, 0] - 100.0, corners[:, 1] - 100.0) <= radius + 1e-6)
    assert rg.drivable.area == pytest.approx(grid_rg.drivable.intersection(Point(center).buffer(radius)).area, rel=1e-3)


def test_crop_splits_polylines_that_leave_the_disc():
    # A U: up the left leg, across the top (outside the disc), down the right leg.
    pts = np.array([(-5.0, 0.0), (-5.0, 10.0), (5.0, 10.0), (5.0, 0.0)])
    dense = np.concatenate([np.linspace(a, b, 21)[:-1] for a, b in itertools.pairwise(pts)] + [pts[-1:]])
    n = len(dense)
    xyz = np.zeros((n + 1, 3), dtype=np.float32)
    xyz[:n, :2] = dense
    xyz[n, :2] = (0.0, -1.0)  # a second polyline: a single point
    ids = np.array([0] * n + [1], dtype=np.int64)
    d = np.zeros((n + 1, 3), dtype=np.float32)
    d[: n - 1, :2] = np.diff(dense, axis=0) / np.linalg.norm(np.diff(dense, axis=0), axis=1)[:, None]
    rg = SynthRoadgraph(
        xyz=xyz,
        dir=d,
        type=np.array([15] * n + [17], dtype=np.int64),
        id=ids,
        drivable=Polygon([(-10, -10), (10, -10), (10, 10), (-10, 10)]),
    )
    cropped = rg.crop((0.0, 0.0), 6.0)
    limit = math.sqrt(36 - 25)  # the legs at x = ±5 leave the disc at y = ±√11
    assert cropped.num_polylines == 3
    assert cropped.id.tolist() == sorted(cropped.id.tolist())
    legs = _polylines(cropped)
    assert [t for t, _xyz, _d in legs] == [15, 15, 17]
    for _t, xyz, dirs in legs[:2]:
        assert np.all(np.abs(xyz[:, 1]) <= limit)
        assert np.all(dirs[-1] == 0)
    assert np.allclose(legs[0][2][0], (0, 1, 0)) and np.allclose(legs[1][2][0], (0, -1, 0))
    assert cropped.drivable.area == pytest.approx(Point(0, 0).buffer(6.0, quad_segs=64).area, rel=1e-6)
    empty = rg.crop((100.0, 100.0), 1.0)
    assert len(empty.xyz) == 0 and empty.num_polylines == 0 and empty.drivable.is_empty


# ----------------------------------------------------------------------------------------------
# Traffic signals


def test_signal_lanes_grid(nets):
    lanes = signal_lanes(nets["grid"])
    net = sumolib.net.readNet(str(nets["grid"]), withPrograms=True)
    tls_ids = sorted(t.getID() for t in net.getTrafficLights())
    assert tls_ids and sorted({s.tls_id for s in lanes}) == tls_ids
    keys = [(s.tls_id, s.link_index, s.lane_id) for s in lanes]
    assert keys == sorted(keys)
    assert len({(s.tls_id, s.lane_id) for s in lanes}) == len(lanes)
    for s in lanes:
        assert isinstance(s, SignalLane)
        programs = net.getTLS(s.tls_id).getPrograms()
        for program in programs.values():
            for phase in program.getPhases():
                assert 0 <= s.link_index < len(phase.state)
        lane = net.getLane(s.lane_id)
        assert lane.getPermissions() != {"pedestrian"}
        links = [c.getTLLinkIndex() for c in lane.getOutgoing() if c.getTLSID() == s.tls_id]
        assert links and s.link_index == min(links)
        assert s.stop_point.dtype == np.float32 and s.stop_point.shape == (3,)
        np.testing.assert_allclose(s.stop_point[:2], lane.getShape()[-1], atol=1e-4)
        assert s.stop_point[2] == 0
    # Every incoming car lane of every traffic light is listed.
    expected = {
        (c.getTLSID(), lane.getID())
        for e in net.getEdges(withInternal=False)
        for lane in e.getLanes()
        for c in lane.getOutgoing()
        if c.getTLSID() and lane.getPermissions() != {"pedestrian"}
    }
    assert {(s.tls_id, s.lane_id) for s in lanes} == expected
    assert signal_lanes(nets["road"]) == []


def test_womd_signal_state_table():
    table = {"r": 4, "y": 5, "u": 5, "G": 6, "g": 6, "s": 3, "o": 8, "O": 0}
    for char, state in table.items():
        assert womd_signal_state(char) == state
    for bad in ("x", "R", "", "GG", "-"):
        with pytest.raises(ValueError):
            womd_signal_state(bad)


# ----------------------------------------------------------------------------------------------
# Determinism, speed, errors


_DIGEST = """
import hashlib, sys
from pathlib import Path
from pipeline.synth.roadgraph import build_roadgraph, signal_lanes
net = Path(sys.argv[1])
rg = build_roadgraph(net, highway=False)
h = hashlib.sha256()
for field in ("xyz", "dir", "type", "id"):
    h.update(getattr(rg, field).tobytes())
h.update(rg.drivable.wkb)
h.update(repr([(s.tls_id, s.link_index, s.lane_id) for s in signal_lanes(net)]).encode())
print(h.hexdigest())
"""


@pytest.mark.slow
def test_deterministic_across_processes_and_hash_seeds(nets):
    """Set and dict orders differ between processes (string hashing is salted per process): the
    roadgraph must not depend on them."""
    digests = set()
    for seed in ("1", "2"):
        env = {**os.environ, "PYTHONHASHSEED": seed}
        res = subprocess.run([sys.executable, "-c", _DIGEST, str(nets["grid"])], capture_output=True, text=True,
                             env=env, timeout=300)  # fmt: skip
        assert res.returncode == 0, res.stderr[-2000:]
        digests.add(res.stdout.strip())
    assert len(digests) == 1, digests


def test_missing_or_broken_network(tmp_path):
    with pytest.raises(UserError, match="not found"):
        build_roadgraph(tmp_path / "nope.net.xml", highway=False)
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id=")
    with pytest.raises(UserError, match="cannot read"):
        signal_lanes(bad)
