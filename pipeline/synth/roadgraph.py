"""SUMO road network (.net.xml) -> WOMD roadgraph polylines, drivable area and signal lanes.

Conventions follow SPEC §1: every polyline is a run of points with one integer `id`, points are
resampled every `spacing` metres (end points kept exactly), `dir` is the unit vector to the next
point of the same polyline and (0, 0, 0) at its last point, z = 0. Road edges (types 15/16) keep
the drivable area on their LEFT (SPEC §2), which is what the offroad metric relies on.

What is emitted, in this order (ids 0..P-1 in that order):
    lane centres    every vehicle lane of every normal edge (type 1 freeway / 2 surface street,
                    3 bike-only), then every vehicle lane of internal junction edges
    road lines      6 between adjacent lanes of one edge (7 where a bike-only lane meets a motor
                    lane); along the shared boundary of a two-way road: 12 (solid double yellow),
                    or 9 (broken single yellow) off the highway at speeds >= 20 m/s
    road edges      the boundary rings of the drivable area, 16 where the boundary separates
                    opposite-direction carriageways (median), 15 elsewhere; a ring is split into
                    one polyline per run of one type, an unsplit ring is closed (first point
                    repeated at the end)
    crosswalks      18, the closed outline of every SUMO crossing
    stop signs      17, one point per incoming vehicle lane of all-way-stop junctions and per
                    stop-controlled ('s' link state) incoming lane of priority-stop junctions

Drivable area: vehicle lanes (bike lanes included) buffered by half their width with flat caps,
plus the outlines of junctions that vehicle edges touch, plus the convex hull of a road-end
U-turn (its lane and the end caps of the two edges) so that dead ends are a bulb without notches;
minus sidewalks and walking areas (crossings stay drivable: they lie on the road); closed then
opened by 5 cm to remove hairline gaps and spikes; holes and parts under 1 m² and parts no vehicle
lane runs through are dropped; exterior rings counter-clockwise, holes clockwise.

Median rule: from every road-edge point a ray is cast along the outward normal (right of the
polyline direction) for up to 20 m; if it re-enters drivable area and the nearest lane on this
side and the nearest lane where the ray re-enters have headings with dot product < -0.5, the point
is a median (16). Runs of either type shorter than 2 m are absorbed by their neighbours.

Everything is a deterministic function of the network file: edges, lanes and junctions are
visited in sorted id order and no set or dict order leaks into the output.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
import sumolib
from shapely.geometry import LineString, MultiLineString, MultiPolygon, Point, Polygon
from shapely.geometry.polygon import orient

from pipeline.util.input_error import InputError, RecordLocation
from sim.scenario import RoadType

# SUMO vehicle classes that make a lane a motor-vehicle lane (anything a car-like object drives on).
MOTOR_CLASSES = frozenset(
    {
        "passenger",
        "private",
        "hov",
        "taxi",
        "bus",
        "coach",
        "delivery",
        "truck",
        "trailer",
        "motorcycle",
        "moped",
        "evehicle",
        "emergency",
        "authority",
        "army",
        "vip",
    }
)

RURAL_SPEED = 20.0  # m/s: two-way roads at least this fast (off the highway) get a broken single yellow
MEDIAN_SEARCH = 20.0  # m: how far across the boundary a median's other carriageway may be
MEDIAN_STEP = 0.25  # m: sampling step of that search
MIN_POINT_GAP = 1e-3  # m: consecutive roadgraph points closer than this are merged
MEDIAN_HEADING_DOT = -0.5  # opposite directions: dot product of the two lane headings below this
MIN_RUN_LENGTH = 2.0  # m: shorter runs of one road-edge type are absorbed by their neighbours
CORNER_COS = math.cos(math.radians(20.0))  # vertices turning more than this are kept when resampling
SLIVER = 0.05  # m: closing radius that removes slivers between lane and junction polygons
MIN_AREA = 1.0  # m²: holes and drivable parts smaller than this are dropped
TWO_WAY_GAP = 0.3  # m: largest offset between the two directions' shared boundaries of a two-way road


@dataclass(eq=False)
class SynthRoadgraph:
    """WOMD roadgraph samples of one network plus its drivable area (SUMO coordinates, metres)."""

    xyz: np.ndarray  # (R, 3) float32
    dir: np.ndarray  # (R, 3) float32
    type: np.ndarray  # (R,) int64
    id: np.ndarray  # (R,) int64
    drivable: Polygon | MultiPolygon  # union of vehicle lanes and junction areas

    @property
    def num_polylines(self) -> int:
        return int(self.id.max()) + 1 if self.id.size else 0

    def crop(self, center_xy, radius: float) -> SynthRoadgraph:
        """Points within `radius` m (Euclidean, xy) of `center_xy`; polylines that leave and re-enter
        the disc become separate polylines; ids renumbered 0..P-1 in order; dir recomputed."""
        cx, cy = (float(v) for v in np.asarray(center_xy, dtype=np.float64).reshape(-1)[:2])
        xy = self.xyz[:, :2].astype(np.float64)
        keep = (xy[:, 0] - cx) ** 2 + (xy[:, 1] - cy) ** 2 <= float(radius) ** 2
        idx = np.flatnonzero(keep)
        if idx.size:
            # A piece starts where the polyline id changes or where points in between were dropped.
            start = np.ones(idx.size, dtype=bool)
            start[1:] = (np.diff(idx) != 1) | (self.id[idx[1:]] != self.id[idx[:-1]])
            new_id = np.cumsum(start).astype(np.int64) - 1
        else:
            new_id = np.zeros(0, dtype=np.int64)
        xyz = self.xyz[idx].copy()
        disc = Point(cx, cy).buffer(float(radius), quad_segs=64)
        return SynthRoadgraph(
            xyz=xyz,
            dir=_directions(xyz, new_id),
            type=self.type[idx].copy(),
            id=new_id,
            drivable=_polygonal(self.drivable.intersection(disc)),
        )


@dataclass(frozen=True)
class SignalLane:
    """One incoming lane controlled by a traffic light, with the stop line at its end."""

    tls_id: str
    link_index: int  # index into the TLS state string
    lane_id: str  # incoming lane controlled by that link
    stop_point: np.ndarray  # (3,) float32 xyz of the stop line (end of the incoming lane)


# SUMO link-state characters -> WOMD traffic-light states (SPEC §1: 0 unknown, 3 arrow go,
# 4/5/6 stop/caution/go, 8 flashing caution).
_SIGNAL_STATES = {
    "r": 4,
    "y": 5,
    "u": 5,
    "G": 6,
    "g": 6,
    "s": 3,
    "o": 8,
    "O": 0,
}


def womd_signal_state(sumo_char: str) -> int:
    """WOMD traffic-light state of one SUMO signal character; ValueError for anything else."""
    try:
        return _SIGNAL_STATES[sumo_char]
    except (KeyError, TypeError):
        raise ValueError(f"unknown SUMO signal state {sumo_char!r}") from None


# ----------------------------------------------------------------------------------------------
# Network access


def _read_net(net_path: Path, **options) -> sumolib.net.Net:
    path = Path(net_path)
    if not path.is_file():
        raise InputError("SUMO network file not found", location=RecordLocation(str(path)))
    try:
        return sumolib.net.readNet(str(path), **options)
    except Exception as exc:  # sumolib raises whatever the XML parser raises
        raise InputError(f"cannot read SUMO network: {exc}", location=RecordLocation(str(path))) from None


def _lane_kind(lane) -> str | None:
    """'motor' for lanes that carry motor vehicles, 'bike' for bicycle-only lanes, else None."""
    allowed = lane.getPermissions()
    if not MOTOR_CLASSES.isdisjoint(allowed):
        return "motor"
    if "bicycle" in allowed:
        return "bike"
    return None


def _is_pedestrian_only(lane) -> bool:
    allowed = lane.getPermissions()
    return "pedestrian" in allowed and _lane_kind(lane) is None


def _sorted_edges(net) -> list:
    return sorted(net.getEdges(withInternal=True), key=lambda e: e.getID())


def _by_index(edge) -> list:
    return sorted(edge.getLanes(), key=lambda lane: lane.getIndex())


def _shape(lane) -> np.ndarray:
    return _dedupe(np.asarray(lane.getShape(), dtype=np.float64).reshape(-1, 2))


# ----------------------------------------------------------------------------------------------
# Polyline geometry


def _dedupe(pts: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Drop points within `tol` m of the point before them."""
    if len(pts) < 2:
        return pts
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return pts[np.concatenate([[True], step > tol])]


def _resample(pts: np.ndarray, spacing: float) -> np.ndarray:
    """Points every <= `spacing` m along the polyline, on the polyline itself.

    The end points and every vertex that turns by more than 20° are kept exactly; in between the
    arc length is split into equal steps no longer than `spacing`.
    """
    pts = _dedupe(pts)
    if len(pts) < 2:
        return pts.copy()
    seg = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg_len)])
    unit = seg / seg_len[:, None]
    cos_turn = np.einsum("ij,ij->i", unit[:-1], unit[1:])
    fixed = np.concatenate([[0], np.flatnonzero(cos_turn < CORNER_COS) + 1, [len(pts) - 1]])
    step = spacing * (1.0 - 2e-4)  # a little under `spacing`, so float32 rounding stays within it
    samples = [np.zeros(1)]
    for a, b in itertools.pairwise(fixed):
        n = max(1, math.ceil((s[b] - s[a]) / step))
        samples.append(np.linspace(s[a], s[b], n + 1)[1:])
    t = np.concatenate(samples)
    out = np.column_stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])])
    # The fixed vertices are sample points too: put them back bit-exact.
    pos = np.searchsorted(t, s[fixed])
    out[pos] = pts[fixed]
    return out


def _offset(pts: np.ndarray, distance: float) -> np.ndarray:
    """The polyline shifted sideways by `distance` (positive = left of its direction), mitred joins."""
    pts = _dedupe(pts)
    seg = np.diff(pts, axis=0)
    unit = seg / np.linalg.norm(seg, axis=1)[:, None]
    normal = np.column_stack([-unit[:, 1], unit[:, 0]])
    vertex_normal = np.empty_like(pts)
    vertex_normal[0] = normal[0]
    vertex_normal[-1] = normal[-1]
    if len(pts) > 2:
        mid = normal[:-1] + normal[1:]
        mid_len = np.linalg.norm(mid, axis=1)
        mid = np.where(mid_len[:, None] > 1e-9, mid / np.maximum(mid_len, 1e-12)[:, None], normal[1:])
        # Mitre: scale so that both adjacent segments end up exactly `distance` away (capped).
        cos_half = np.clip(np.einsum("ij,ij->i", mid, normal[1:]), 0.25, 1.0)
        vertex_normal[1:-1] = mid / cos_half[:, None]
    return pts + distance * vertex_normal


def _directions(xyz: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Unit vector to the next point of the same polyline, (0, 0, 0) at each polyline's last point."""
    out = np.zeros((len(xyz), 3), dtype=np.float32)
    if len(xyz) < 2:
        return out
    p = xyz.astype(np.float64)
    diff = p[1:] - p[:-1]
    norm = np.linalg.norm(diff, axis=1)
    valid = (ids[1:] == ids[:-1]) & (norm > 0)
    d = np.zeros_like(diff)
    d[valid] = diff[valid] / norm[valid, None]
    out[:-1] = d.astype(np.float32)
    return out


def _polygonal(geom) -> Polygon | MultiPolygon:
    """The polygonal part of a geometry as a Polygon or MultiPolygon (empty Polygon if none)."""
    polys = [g for g in shapely.get_parts(geom) if isinstance(g, Polygon) and not g.is_empty]
    if not polys:
        return Polygon()
    if len(polys) == 1:
        return polys[0]
    return MultiPolygon(polys)


def _polygon_of(shape) -> list[Polygon]:
    """Valid polygons of a SUMO outline (junction or walking area); empty for degenerate shapes."""
    pts = _dedupe(np.asarray(shape, dtype=np.float64).reshape(-1, 2))
    if len(pts) < 3:
        return []
    poly = shapely.make_valid(Polygon(pts))
    return [g for g in shapely.get_parts(_polygonal(poly)) if g.area > 1e-6]


def _lane_area(lane) -> Polygon | None:
    pts = _shape(lane)
    if len(pts) < 2:
        return None
    area = LineString(pts).buffer(lane.getWidth() / 2.0, cap_style="flat", join_style="mitre")
    return area if not area.is_empty else None


# ----------------------------------------------------------------------------------------------
# Roadgraph


class _Polylines:
    """Accumulates resampled polylines with their WOMD types."""

    def __init__(self, spacing: float) -> None:
        self.spacing = spacing
        self.parts: list[np.ndarray] = []
        self.types: list[int] = []

    def add(self, pts: np.ndarray, rg_type: int, *, resample: bool = True) -> None:
        pts = _resample(pts, self.spacing) if resample else np.asarray(pts, dtype=np.float64)
        # Points within MIN_POINT_GAP of the previous one (float32 rounding of restored vertices)
        # would give a meaningless `dir` and flip the offroad sign next to them: drop them.
        pts = _dedupe(pts, MIN_POINT_GAP)
        if len(pts) == 0:
            return
        self.parts.append(pts)
        self.types.append(rg_type)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        if not self.parts:
            empty3 = np.zeros((0, 3), dtype=np.float32)
            return empty3, empty3.copy(), np.zeros(0, np.int64), np.zeros(0, np.int64)
        counts = np.array([len(p) for p in self.parts])
        xy = np.concatenate(self.parts)
        xyz = np.zeros((len(xy), 3), dtype=np.float32)
        xyz[:, :2] = xy.astype(np.float32)
        ids = np.repeat(np.arange(len(self.parts), dtype=np.int64), counts)
        types = np.repeat(np.asarray(self.types, dtype=np.int64), counts)
        return xyz, _directions(xyz, ids), types, ids


def build_roadgraph(net_path: Path, *, highway: bool, spacing: float = 0.5) -> SynthRoadgraph:
    """Convert a SUMO network into WOMD roadgraph samples and the drivable-area polygon.

    `highway` selects freeway lane centres (type 1) instead of surface streets (type 2) and keeps
    two-way centre lines solid double yellow regardless of speed.
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    net = _read_net(net_path, withInternal=True)
    edges = _sorted_edges(net)
    normal = [e for e in edges if e.getFunction() == ""]
    internal = [e for e in edges if e.getFunction() == "internal"]
    crossings = [e for e in edges if e.getFunction() == "crossing"]
    walkingareas = [e for e in edges if e.getFunction() == "walkingarea"]
    lane_type = {
        "motor": RoadType.LANE_FREEWAY if highway else RoadType.LANE_SURFACE_STREET,
        "bike": RoadType.LANE_BIKE,
    }

    out = _Polylines(spacing)
    vehicle_lanes = []  # lanes of normal edges, then of internal edges
    for edge in normal + internal:
        for lane in edge.getLanes():
            kind = _lane_kind(lane)
            if kind is None or len(_shape(lane)) < 2:
                continue
            vehicle_lanes.append(lane)
            out.add(_shape(lane), lane_type[kind])

    _add_lane_lines(out, normal)
    _add_centre_lines(out, normal, highway)

    drivable = _drivable_area(net, vehicle_lanes, normal, walkingareas)
    _add_road_edges(out, drivable, vehicle_lanes, spacing)

    for edge in crossings:
        for lane in edge.getLanes():
            area = _lane_area(lane)
            if area is None:
                continue
            ring = orient(area, sign=1.0).exterior
            out.add(np.asarray(ring.coords), RoadType.CROSSWALK)

    for lane in _stop_sign_lanes(net):
        out.add(_shape(lane)[-1:], RoadType.STOP_SIGN, resample=False)

    xyz, dirs, types, ids = out.arrays()
    return SynthRoadgraph(xyz=xyz, dir=dirs, type=types, id=ids, drivable=drivable)


def _add_lane_lines(out: _Polylines, normal_edges: list) -> None:
    """Lane boundaries between adjacent vehicle lanes of one edge (index 0 is the rightmost lane)."""
    for edge in normal_edges:
        lanes = _by_index(edge)
        for right, left in itertools.pairwise(lanes):
            kinds = (_lane_kind(right), _lane_kind(left))
            if None in kinds:
                continue
            pts = _shape(right)
            if len(pts) < 2:
                continue
            line_type = RoadType.BROKEN_SINGLE_WHITE if kinds[0] == kinds[1] else RoadType.SOLID_SINGLE_WHITE
            out.add(_offset(pts, right.getWidth() / 2.0), line_type)


def _add_centre_lines(out: _Polylines, normal_edges: list, highway: bool) -> None:
    """One line along the shared boundary of each two-way road (emitted for the smaller edge id)."""
    for edge in normal_edges:
        fr, to = edge.getFromNode(), edge.getToNode()
        reverse = sorted(
            (e for e in fr.getIncoming() if e.getFromNode() is to and e.getFunction() == ""),
            key=lambda e: e.getID(),
        )
        if not reverse or reverse[0].getID() <= edge.getID():
            continue
        other = reverse[0]
        mine = max(edge.getLanes(), key=lambda lane: lane.getIndex())
        theirs = max(other.getLanes(), key=lambda lane: lane.getIndex())
        if _lane_kind(mine) != "motor" or _lane_kind(theirs) != "motor":
            continue
        pts = _shape(mine)
        their_pts = _shape(theirs)
        if len(pts) < 2 or len(their_pts) < 2:
            continue
        line = _offset(pts, mine.getWidth() / 2.0)
        # No gap: the reverse edge's leftmost lane must sit half its width beyond the line.
        probe = _resample(line, 1.0)
        dist = shapely.distance(shapely.points(probe), LineString(their_pts))
        if abs(float(np.median(dist)) - theirs.getWidth() / 2.0) > TWO_WAY_GAP:
            continue
        speed = max(lane.getSpeed() for lane in (*edge.getLanes(), *other.getLanes()))
        rural = not highway and speed >= RURAL_SPEED
        out.add(line, RoadType.BROKEN_SINGLE_YELLOW if rural else RoadType.SOLID_DOUBLE_YELLOW)


def _drivable_area(net, vehicle_lanes: list, normal_edges: list, walkingareas: list) -> Polygon | MultiPolygon:
    """Union of vehicle lanes and vehicle junctions, minus sidewalks and walking areas, cleaned."""
    pieces = [a for a in (_lane_area(lane) for lane in vehicle_lanes) if a is not None]
    vehicle_nodes = set()
    for edge in normal_edges:
        if any(_lane_kind(lane) is not None for lane in edge.getLanes()):
            vehicle_nodes.add(edge.getFromNode().getID())
            vehicle_nodes.add(edge.getToNode().getID())
    for node in sorted(net.getNodes(), key=lambda n: n.getID()):
        if node.getID() in vehicle_nodes:
            pieces.extend(_polygon_of(node.getShape()))
    for edge in normal_edges:
        links = [c for lane in _by_index(edge) if _lane_kind(lane) is not None for c in lane.getOutgoing()]
        if not links or any(c.getDirection() != "t" for c in links):
            continue  # only at road ends, where turning around is the one way on
        for conn in links:
            area = _turnaround_area(net, conn)
            if area is not None:
                pieces.append(area)
    pedestrian = []
    for edge in walkingareas:
        for lane in edge.getLanes():
            pedestrian.extend(_polygon_of(lane.getShape()))
    for edge in normal_edges:
        for lane in edge.getLanes():
            if _is_pedestrian_only(lane):
                area = _lane_area(lane)
                if area is not None:
                    pedestrian.append(area)
    if not pieces or not vehicle_lanes:
        return Polygon()
    area = shapely.union_all(pieces)
    if pedestrian:
        area = area.difference(shapely.union_all(pedestrian))
    # Closing then opening: fills hairline gaps between lane and junction polygons, then removes
    # hairline spikes left where sidewalks and walking areas were cut out.
    area = area.buffer(SLIVER, join_style="mitre").buffer(-2.0 * SLIVER, join_style="mitre")
    area = area.buffer(SLIVER, join_style="mitre")
    # Keep only the parts a vehicle lane runs through: pieces of junction outlines left beyond a
    # sidewalk are not road.
    centres = MultiLineString([_shape(lane) for lane in vehicle_lanes])
    polys = []
    for poly in shapely.get_parts(_polygonal(area)):
        if poly.area < MIN_AREA or not poly.intersects(centres):
            continue
        holes = [ring for ring in poly.interiors if Polygon(ring).area >= MIN_AREA]
        polys.append(orient(Polygon(poly.exterior, holes), sign=1.0))
    if not polys:
        return Polygon()
    return polys[0] if len(polys) == 1 else MultiPolygon(polys)


def _cap(pts: np.ndarray, width: float, at_end: bool) -> np.ndarray:
    """The two corners of a lane's flat cap at its start or end."""
    a, b = (pts[-2], pts[-1]) if at_end else (pts[0], pts[1])
    d = (b - a) / np.linalg.norm(b - a)
    centre = b if at_end else a
    normal = np.array([-d[1], d[0]]) * (width / 2.0)
    return np.stack([centre + normal, centre - normal])


def _turnaround_area(net, conn) -> Polygon | None:
    """Convex hull of a road-end U-turn: its internal lane plus the end caps of the two edges' lanes.

    A U-turn's lane band alone leaves wedge-shaped notches against the road's end; the hull fills
    them (the inside of a U-turn lies between the two directions' lanes, which is road anyway).
    """
    via = conn.getViaLaneID()
    if not via or not net.hasEdge(via[: via.rfind("_")]):
        return None
    band = _lane_area(net.getLane(via))
    if band is None:
        return None
    corners = [np.asarray(band.exterior.coords)]
    for edge, at_end in ((conn.getFrom(), True), (conn.getTo(), False)):
        for lane in edge.getLanes():
            pts = _shape(lane)
            if _lane_kind(lane) is not None and len(pts) >= 2:
                corners.append(_cap(pts, lane.getWidth(), at_end=at_end))
    corners = np.concatenate(corners)
    hull = shapely.multipoints(corners).convex_hull
    return hull if isinstance(hull, Polygon) and hull.area > 0 else None


def _add_road_edges(out: _Polylines, drivable, vehicle_lanes: list, spacing: float) -> None:
    """Boundary rings of the drivable area (drivable on the left), split into 15/16 runs."""
    if drivable.is_empty:
        return
    rings = []
    for poly in shapely.get_parts(drivable):
        poly = orient(poly, sign=1.0)
        rings.append(poly.exterior)
        rings.extend(poly.interiors)
    if not rings:
        return
    heading = _LaneHeadings(vehicle_lanes)
    shapely.prepare(drivable)
    min_run = max(1, math.ceil(MIN_RUN_LENGTH / spacing))
    for ring in rings:
        pts = _resample(np.asarray(ring.coords), spacing)  # closed: pts[0] == pts[-1]
        ring_pts = pts[:-1]
        if len(ring_pts) < 3:
            continue
        types = _classify_boundary(ring_pts, drivable, heading)
        types = _absorb_short_runs(types, min_run)
        starts = np.flatnonzero(types != np.roll(types, 1))
        if starts.size == 0:
            out.add(pts, int(types[0]), resample=False)
            continue
        n = len(ring_pts)
        for k, a in enumerate(starts):
            b = starts[(k + 1) % len(starts)]
            idx = np.arange(a, a + ((b - a) % n or n) + 1) % n  # the run plus the next run's first point
            out.add(ring_pts[idx], int(types[a]), resample=False)


class _LaneHeadings:
    """Direction of the nearest vehicle-lane segment to a query point."""

    def __init__(self, lanes: list) -> None:
        segs, dirs = [], []
        for lane in lanes:
            pts = _shape(lane)
            if len(pts) < 2:
                continue
            d = np.diff(pts, axis=0)
            n = np.linalg.norm(d, axis=1)
            segs.append(np.stack([pts[:-1], pts[1:]], axis=1))
            dirs.append(d / n[:, None])
        self.dirs = np.concatenate(dirs) if dirs else np.zeros((0, 2))
        self.tree = shapely.STRtree(shapely.linestrings(np.concatenate(segs))) if segs else None

    def at(self, xy: np.ndarray) -> np.ndarray:
        if self.tree is None or len(xy) == 0:
            return np.zeros((len(xy), 2))
        pairs = self.tree.query_nearest(shapely.points(xy), all_matches=False)
        out = np.zeros((len(xy), 2))
        out[pairs[0]] = self.dirs[pairs[1]]
        return out


def _classify_boundary(ring_pts: np.ndarray, drivable, heading: _LaneHeadings) -> np.ndarray:
    """16 where the outward normal meets drivable area again within MEDIAN_SEARCH m and the lanes on
    both sides run in opposite directions, 15 elsewhere."""
    n = len(ring_pts)
    tangent = np.roll(ring_pts, -1, axis=0) - np.roll(ring_pts, 1, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1), 1e-12)[:, None]
    outward = np.column_stack([tangent[:, 1], -tangent[:, 0]])  # right of travel: away from drivable
    steps = np.arange(0.3, MEDIAN_SEARCH + 1e-9, MEDIAN_STEP)
    probe = ring_pts[:, None, :] + steps[None, :, None] * outward[:, None, :]
    inside = shapely.contains_xy(drivable, probe[..., 0].ravel(), probe[..., 1].ravel()).reshape(n, len(steps))
    hit = inside.any(axis=1)
    types = np.full(n, RoadType.ROAD_EDGE_BOUNDARY, dtype=np.int64)
    if not hit.any():
        return types
    rows = np.flatnonzero(hit)
    first = inside[rows].argmax(axis=1)
    far = ring_pts[rows] + (steps[first] + 0.3)[:, None] * outward[rows]
    near = ring_pts[rows] - 0.3 * outward[rows]
    dot = np.einsum("ij,ij->i", heading.at(near), heading.at(far))
    types[rows[dot < MEDIAN_HEADING_DOT]] = RoadType.ROAD_EDGE_MEDIAN
    return types


def _absorb_short_runs(types: np.ndarray, min_run: int) -> np.ndarray:
    """Flip cyclic runs shorter than `min_run` points to their neighbours' type, shortest first."""
    types = types.copy()
    n = len(types)
    while True:
        starts = np.flatnonzero(types != np.roll(types, 1))
        if starts.size < 2:  # one type all around (two types always give >= 2 runs)
            return types
        lengths = (np.roll(starts, -1) - starts) % n
        k = int(np.argmin(lengths))
        if lengths[k] >= min_run:
            return types
        idx = np.arange(starts[k], starts[k] + lengths[k]) % n
        types[idx] = types[(starts[k] - 1) % n]


def _stop_sign_lanes(net) -> list:
    """Incoming vehicle lanes that end at a stop line: all of an all-way stop, the 's' links of a
    priority stop."""
    lanes = []
    for node in sorted(net.getNodes(), key=lambda n: n.getID()):
        kind = node.getType()
        if kind not in ("allway_stop", "priority_stop"):
            continue
        for edge in sorted(node.getIncoming(), key=lambda e: e.getID()):
            if edge.getFunction() != "":
                continue
            for lane in _by_index(edge):
                if _lane_kind(lane) is None or len(_shape(lane)) < 1:
                    continue
                if kind == "allway_stop" or any(c.getState() == "s" for c in lane.getOutgoing()):
                    lanes.append(lane)
    return lanes


# ----------------------------------------------------------------------------------------------
# Traffic signals


def signal_lanes(net_path: Path) -> list[SignalLane]:
    """Every (traffic light, incoming vehicle lane) pair with the lane's first link index.

    Sorted by (tls id, link index, lane id). The stop point is the end of the incoming lane (z = 0).
    """
    net = _read_net(net_path)
    result = []
    for tls in sorted(net.getTrafficLights(), key=lambda t: t.getID()):
        first: dict[str, tuple[int, object]] = {}
        for in_lane, _out_lane, link in tls.getConnections():
            if in_lane.getEdge().getFunction() != "" or _lane_kind(in_lane) is None:
                continue
            lane_id = in_lane.getID()
            if lane_id not in first or link < first[lane_id][0]:
                first[lane_id] = (int(link), in_lane)
        for lane_id, (link, lane) in first.items():
            end = _shape(lane)[-1]
            stop = np.array([end[0], end[1], 0.0], dtype=np.float32)
            result.append(SignalLane(tls_id=tls.getID(), link_index=link, lane_id=lane_id, stop_point=stop))
    result.sort(key=lambda s: (s.tls_id, s.link_index, s.lane_id))
    return result
