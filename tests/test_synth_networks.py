"""SUMO network families, demand and tool plumbing (pipeline.synth.networks, .demand, .sumo): structure,
determinism, simulation."""

from __future__ import annotations

import contextlib
import io
import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import sumolib

from pipeline.synth import networks, sumo
from pipeline.synth.demand import Demand, build_demand
from pipeline.synth.networks import FAMILIES, Network, build_network
from pipeline.synth.sumo import sumo_binary, sumo_home
from sim.errors import UserError

pytestmark = pytest.mark.slow  # SUMO runs

SEED = 3
DURATION_S = 120.0


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict[str, tuple[Network, Demand]]:
    work = tmp_path_factory.mktemp("synth_nets")
    out = {}
    for family in FAMILIES:
        net = build_network(family, SEED, work)
        out[family] = (net, build_demand(net, SEED, DURATION_S, work))
    return out


def _read(net: Network, pedestrians: bool = False) -> sumolib.net.Net:
    return sumolib.net.readNet(str(net.net_path), withPedestrianConnections=pedestrians)


def _roads(road: sumolib.net.Net) -> list:
    """Normal edges that carry cars (not sidewalks-only, crossings or internal edges)."""
    return [e for e in road.getEdges(withInternal=False) if e.getFunction() == "" and e.allows("passenger")]


def _car_lanes(edge) -> list:
    return [ln for ln in edge.getLanes() if ln.allows("passenger")]


def _heading_change_deg(shape) -> np.ndarray:
    pts = np.asarray(shape, dtype=np.float64)
    seg = np.diff(pts, axis=0)
    h = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    return np.degrees(h - h[0])


# ---- installation and errors


def test_sumo_tools_are_found():
    assert (sumo_home() / "tools" / "randomTrips.py").is_file()
    for name in ("sumo", "netgenerate", "netconvert"):
        assert Path(sumo_binary(name)).is_file()
    with pytest.raises(UserError, match="no_such_tool"):
        sumo_binary("no_such_tool")


def test_unknown_family_is_an_input_error(tmp_path):
    with pytest.raises(UserError) as err:
        build_network("motorway", 1, tmp_path)
    msg = str(err.value)
    assert "'motorway'" in msg and all(f in msg for f in FAMILIES) and "\n" not in msg
    assert not any(tmp_path.iterdir())


def test_failing_tool_names_itself_and_its_stderr(tmp_path):
    with pytest.raises(UserError) as err:
        sumo.run_tool(
            "netconvert", [sumo_binary("netconvert"), "--node-files", str(tmp_path / "missing.nod.xml")], tmp_path
        )
    msg = str(err.value)
    assert msg.startswith("netconvert failed") and "missing.nod.xml" in msg and "\n" not in msg


def test_failing_random_trips_names_itself(tmp_path):
    tool = str(sumo_home() / "tools" / "randomTrips.py")
    with pytest.raises(UserError) as err:
        sumo.run_parallel(
            [("randomTrips.py (car)", [sys.executable, tool, "-n", str(tmp_path / "missing.net.xml")])], tmp_path
        )
    msg = str(err.value)
    assert msg.startswith("randomTrips.py (car) failed") and "missing.net.xml" in msg and "\n" not in msg


def test_demand_on_a_broken_network_is_an_input_error(tmp_path):
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='x'")
    net = Network("grid", 1, bad, {}, True, False)
    with pytest.raises(UserError, match="cannot read SUMO network"):
        build_demand(net, 1, 60.0, tmp_path / "work")
    assert not (tmp_path / "work").exists() or list((tmp_path / "work").iterdir()) == []


def test_failed_build_leaves_no_files(tmp_path, monkeypatch):
    def broken(rng, seed, tmp):
        (tmp / "bad.edg.xml").write_text("<edges><edge id='e' from='nowhere' to='void'/></edges>\n")
        return {}, ["--edge-files", str(tmp / "bad.edg.xml")]

    monkeypatch.setitem(networks._BUILDERS, "rural", broken)
    with pytest.raises(UserError, match="netconvert failed"):
        build_network("rural", 1, tmp_path / "work")
    assert list((tmp_path / "work").iterdir()) == []  # no .net.xml, no scratch folder


def test_demand_rejects_a_nonpositive_duration(built, tmp_path):
    with pytest.raises(UserError, match="duration"):
        build_demand(built["tjunction"][0], 1, 0.0, tmp_path)


# ---- network structure per family


def test_every_family_builds_with_recorded_params(built):
    for family, (net, demand) in built.items():
        assert net.family == family and net.seed == SEED and net.net_path.is_file()
        assert net.net_path.parent == demand.route_files[0].parent
        assert net.has_sidewalks == (family in ("grid", "roundabout", "tjunction"))
        assert net.highway == (family == "highway")
        json.dumps(net.params)  # plain JSON types, recorded by callers
        json.dumps(demand.params)
        assert 3.2 <= net.params["lane_width_m"] <= 3.7
        leftovers = [p.name for p in net.net_path.parent.iterdir() if p.name.startswith(".build-")]
        assert leftovers == []


def test_lane_widths_and_speed_limits(built):
    limits = {"grid": (11.0, 17.0), "roundabout": (7.0, 14.0), "rural": (13.8, 25.0), "highway": (16.0, 33.4)}
    limits["tjunction"] = (11.0, 17.0)
    for family, (net, _) in built.items():
        road = _read(net)
        for e in _roads(road):
            for ln in _car_lanes(e):
                assert 3.19 <= ln.getWidth() <= 3.71, (family, ln.getID(), ln.getWidth())
            lo, hi = limits[family]
            assert lo <= e.getSpeed() <= hi, (family, e.getID(), e.getSpeed())
    highway = _read(built["highway"][0])
    assert max(e.getSpeed() for e in _roads(highway)) >= 27.7
    rural = _read(built["rural"][0])
    assert max(e.getSpeed() for e in _roads(rural)) >= 22.2


def test_grid_has_lights_other_junctions_sidewalks_and_crossings(built):
    net = built["grid"][0]
    road = _read(net, pedestrians=True)
    assert len(road.getTrafficLights()) >= 1
    types = {n.getType() for n in road.getNodes()}
    assert "traffic_light" in types and types & {"priority", "priority_stop", "allway_stop"}
    crossings = [e for e in road.getEdges(withInternal=True) if e.getFunction() == "crossing"]
    assert len(crossings) >= 4
    sidewalks = [ln for e in road.getEdges() for ln in e.getLanes() if ln.getPermissions() == {"pedestrian"}]
    assert len(sidewalks) >= len(_roads(road))  # every street has a sidewalk
    lanes = {len(_car_lanes(e)) for e in _roads(road)}
    assert lanes <= {1, 2, 3} and max(lanes) >= 2  # arterials
    xs = [n.getCoord()[0] for n in road.getNodes()]
    assert max(xs) - min(xs) >= 3 * 80


def test_roundabout_has_a_ring_and_its_arms(built):
    net = built["roundabout"][0]
    road = _read(net)
    rings = road.getRoundabouts()
    assert len(rings) == 1
    ring_nodes = rings[0].getNodes()
    assert len(ring_nodes) == net.params["arms"] and 3 <= len(ring_nodes) <= 5
    arm_edges = [e for e in _roads(road) if e.getID().startswith("in")]
    assert len(arm_edges) == net.params["arms"]
    assert all(100 <= L <= 200 for L in net.params["arm_lengths_m"])
    drawn = dict(enumerate(net.params["arm_lengths_m"]))
    for e in arm_edges:  # the drawn length, give or take the crosswalk at the ring
        assert drawn[int(e.getID()[2:])] - 12 <= e.getLength() <= drawn[int(e.getID()[2:])] + 12, e.getID()
    assert _read(net, pedestrians=True).getEdges(withInternal=True)  # loads with crossings


def test_rural_road_is_curvy_with_one_lane_per_direction(built):
    net = built["rural"][0]
    road = _read(net)
    roads = _roads(road)
    assert all(len(_car_lanes(e)) == 1 for e in roads)
    main = [e for e in roads if e.getID().startswith("m")]
    assert {e.getID() for e in main} >= {"m0", "m0r"}  # both directions
    assert 1000 <= sum(e.getLength() for e in main) / 2 <= 3000 + 50
    shape = [p for e in sorted(main, key=lambda e: e.getID()) if not e.getID().endswith("r")
             for p in e.getLanes()[0].getShape()]  # fmt: skip
    assert len(shape) >= 100
    turn = _heading_change_deg(shape)
    assert turn.max() - turn.min() >= 20.0
    # radius from the heading change over ~20 m windows of the lane's 5 m shape points
    lane = max(main, key=lambda e: e.getLength()).getLanes()[0].getShape()
    pts = np.asarray(lane)
    seg = np.diff(pts, axis=0)
    h = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    length = np.hypot(seg[:, 0], seg[:, 1])
    k = 4
    dh = np.abs(h[k:] - h[:-k])
    dl = np.array([length[i : i + k].sum() for i in range(len(h) - k)])
    with np.errstate(divide="ignore"):
        radius = dl / dh
    assert radius.min() >= 50.0
    assert net.params["min_radius_m"] >= 60.0


def test_highway_has_lanes_ramps_and_a_median(built):
    net = built["highway"][0]
    road = _read(net)
    roads = _roads(road)
    n = net.params["lanes_per_direction"]
    main = [e for e in roads if "_hw" in e.getID()]
    assert 2 <= n <= 4 and {len(_car_lanes(e)) for e in main} == {n, n + 1}  # + accel/decel lanes
    ramps_in = [e for e in roads if len(_car_lanes(e)) <= 2 and not e.getIncoming() and e.getOutgoing()]
    ramps_in = [e for e in ramps_in if any(len(_car_lanes(o)) >= 3 for o in e.getOutgoing())]
    ramps_out = [e for e in roads if len(_car_lanes(e)) <= 2 and e.getIncoming() and not e.getOutgoing()]
    ramps_out = [e for e in ramps_out if any(len(_car_lanes(i)) >= 3 for i in e.getIncoming())]
    assert len(ramps_in) >= 1 and len(ramps_out) >= 1
    # median: the inner (leftmost) lanes of the two carriageways stay apart by the gap
    from shapely.geometry import LineString

    def inner_edge_line(prefix):
        lines = []
        for e in main:
            if e.getID().startswith(prefix):
                lane = e.getLanes()[-1]  # leftmost lane
                lines.append(LineString(lane.getShape()))
        return lines

    a, b = inner_edge_line("a_"), inner_edge_line("b_")
    w = net.params["lane_width_m"]
    gap = min(x.distance(y) for x in a for y in b) - w  # centre-line distance minus half a lane each side
    assert gap >= 3.5 and abs(gap - net.params["median_gap_m"]) < 1.0
    assert sum(e.getLength() for e in main) / 2 >= 2400


def test_tjunction_has_three_legged_junctions(built):
    net = built["tjunction"][0]
    road = _read(net)
    roads = _roads(road)
    legs = {}
    for e in roads:
        for a, b in ((e.getFromNode(), e.getToNode()), (e.getToNode(), e.getFromNode())):
            legs.setdefault(a.getID(), set()).add(b.getID())
    three = [nid for nid, nb in legs.items() if len(nb) == 3]
    assert len(three) == net.params["junctions"] >= 1
    types = {road.getNode(nid).getType() for nid in three}
    assert types <= {"priority", "priority_stop", "traffic_light"}


# ---- determinism


def test_same_seed_gives_identical_files_and_other_seed_differs(built, tmp_path):
    for family in FAMILIES:
        first = built[family][0]
        again = build_network(family, SEED, tmp_path / "again")
        other = build_network(family, SEED + 1, tmp_path / "other")
        assert again.net_path.read_bytes() == first.net_path.read_bytes(), family
        assert again.params == first.params
        assert other.net_path.read_bytes() != first.net_path.read_bytes(), family
        assert other.params != first.params
        assert b"generated on" not in first.net_path.read_bytes()  # no dated header
    # demand: a city family has every kind of file (cars, heavy, initial, bicycles, pedestrians)
    net, demand = built["tjunction"]
    again = build_demand(build_network("tjunction", SEED, tmp_path / "again"), SEED, DURATION_S, tmp_path / "again")
    files = demand.route_files + demand.additional_files
    files_again = again.route_files + again.additional_files
    assert [p.name for p in files] == [p.name for p in files_again]
    for pa, pb in zip(files, files_again, strict=True):
        assert pa.read_bytes() == pb.read_bytes(), pa.name
        assert b"generated on" not in pa.read_bytes()
    other = build_demand(net, SEED + 1, DURATION_S, tmp_path / "other")
    assert other.route_files[0].read_bytes() != demand.route_files[0].read_bytes()


# ---- demand


def _vtypes(demand: Demand) -> dict[str, ET.Element]:
    root = ET.parse(demand.additional_files[0]).getroot()
    return {v.get("id"): v for v in root.iter("vType")}


def test_demand_classes_sizes_and_lane_change_attributes(built):
    for family, (net, demand) in built.items():
        vt = _vtypes(demand)
        classes = {v.get("vClass") for v in vt.values()}
        city = net.has_sidewalks
        assert {"passenger", "truck", "bus"} <= classes
        assert ("bicycle" in classes) == city and ("pedestrian" in classes) == city
        for v in vt.values():
            length, width = float(v.get("length")), float(v.get("width"))
            cls = v.get("vClass")
            if cls == "passenger":
                assert 3.8 <= length <= 5.5 and 1.6 <= width <= 2.1
            elif cls in ("truck", "bus"):
                assert 9.5 <= length <= 12.5 and 2.4 <= width <= 2.6
            elif cls == "bicycle":
                assert 1.5 <= length <= 1.9 and 0.5 <= width <= 0.8
            else:
                assert length <= 0.5 and width <= 0.7
            if cls != "pedestrian":
                assert v.get("lcStrategic") is not None and v.get("latAlignment") is not None
        names = {p.name.split(".")[-3] for p in demand.route_files}
        expected = {"car", "heavy", "init"} | ({"bike", "ped"} if city else set())
        assert names == expected, family
        used, counts = set(), {}
        for p in demand.route_files:
            root = ET.parse(p).getroot()
            ids = [t.get("id") for t in root.iter("trip")] + [t.get("id") for t in root.iter("person")]
            role = p.name.split(".")[-3]
            assert ids or role == "heavy", p.name  # few trucks and buses: a short run may have none
            counts[role] = counts.get(role, 0) + len(ids)
            assert all(i.startswith(p.name.split(".")[-3] + ".") for i in ids)  # unique prefixes
            used |= {t.get("type") for t in root.iter("trip")} | {t.get("type") for t in root.iter("person")}
            assert not any(True for _ in root.iter("vType"))  # types only come from the vType file
        distributions = {d.get("id") for d in ET.parse(demand.additional_files[0]).getroot().iter("vTypeDistribution")}
        assert used <= distributions | set(vt), family
        assert {"car", "mix"} <= used
        assert counts["car"] > counts.get("heavy", 0)  # mostly passenger cars
    heavy = next(p for p in built["highway"][1].route_files if ".heavy." in p.name)
    assert ET.parse(heavy).getroot().find("trip") is not None  # trucks on the highway


def test_demand_departures_span_the_duration(built):
    demand = built["grid"][1]
    car = next(p for p in demand.route_files if p.name.endswith(".car.rou.xml"))
    departs = [float(t.get("depart")) for t in ET.parse(car).getroot().iter("trip")]
    assert min(departs) < 10.0 and max(departs) > DURATION_S - 20.0 and max(departs) < DURATION_S
    init = next(p for p in demand.route_files if p.name.endswith(".init.rou.xml"))
    trips = list(ET.parse(init).getroot().iter("trip"))
    assert all(float(t.get("depart")) <= 1.0 for t in trips) and len(trips) >= 5
    assert all(t.get("departPos") == "random_free" for t in trips)


# ---- simulation


def _libsumo():
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    return libsumo


@pytest.mark.parametrize("family", FAMILIES)
def test_simulation_runs_and_objects_move(built, family):
    net, demand = built[family]
    ls = _libsumo()
    ls.start([
        sumo_binary("sumo"), "-n", str(net.net_path),
        "-r", ",".join(str(p) for p in demand.route_files), "-a", ",".join(str(p) for p in demand.additional_files),
        "--step-length", "0.1", "--no-step-log", "true", "--no-warnings", "true", "--seed", "1",
        "--lanechange.duration", "3", "--collision.action", "warn", "--time-to-teleport", "-1",
    ])  # fmt: skip
    try:
        seen, persons, classes = {}, {}, set()
        lane_changes = 0
        lane_of: dict[str, int] = {}
        collisions = 0
        for step in range(600):
            ls.simulationStep()
            collisions += ls.simulation.getCollidingVehiclesNumber()
            for vid in ls.simulation.getDepartedIDList():
                classes.add(ls.vehicle.getVehicleClass(vid))
            if step % 10 == 9:
                for vid in ls.vehicle.getIDList():
                    seen.setdefault(vid, []).append(ls.vehicle.getPosition(vid))
                    idx = ls.vehicle.getLaneIndex(vid)
                    if not ls.vehicle.getLaneID(vid).startswith(":") and lane_of.get(vid, idx) != idx:
                        lane_changes += 1
                    lane_of[vid] = idx
                for pid in ls.person.getIDList():
                    persons.setdefault(pid, []).append(ls.person.getPosition(pid))
    finally:
        ls.close()

    def moved(tracks, metres):
        return sum(1 for t in tracks.values() if len(t) >= 2 and math.dist(t[0], t[-1]) > metres)

    assert len(seen) >= 5, family  # a quiet rural road has a handful of vehicles in a minute
    assert moved(seen, 50.0) >= 3, family
    assert "passenger" in classes
    assert collisions == 0, family
    if net.has_sidewalks:
        assert len(persons) >= 3 and moved(persons, 5.0) >= 1, family
    else:
        assert not persons
    if family == "highway":
        assert lane_changes >= 3
