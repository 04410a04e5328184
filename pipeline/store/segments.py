"""Static rectangle segments (SPEC §3), computed once per scenario at ingest, in world frame.

Route: the SDC's valid logged xy (t = 0..90), RDP-simplified; width = SDC width.
Road edges: roadgraph polylines of types 15/16 (valid points), RDP-simplified; width 0.5 m.
Each pair of consecutive control points becomes a rectangle (centre x, y; width; length; yaw).
Segments longer than `max_segment_length` are cut into equal pieces so that the tokeniser's
field-of-view crop by centre never drops a long straight edge that crosses the view (an ecd
choice, documented in docs/store.md; 0 disables it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from pipeline.store.rdp import rdp_keep
from pipeline.womd.features import WomdScenario
from sim.scenario import CURRENT_STEP, ROAD_EDGE_TYPES


@dataclass(frozen=True)
class SegmentConfig:
    """How static elements become rectangles. Lengths in metres."""

    route_epsilon: float = 0.5  # RDP tolerance for the SDC route
    edge_epsilon: float = 0.5  # RDP tolerance for road edges (15/16)
    max_segment_length: float = 10.0  # cut longer segments into equal pieces; 0 = never
    edge_width: float = 0.5  # paper: road-edge rectangles are 0.5 m wide

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Segments:
    """N rectangles: centre (x, y) [m], length along yaw [m], yaw [rad], source polyline index."""

    x: np.ndarray  # (N,) float32
    y: np.ndarray  # (N,) float32
    length: np.ndarray  # (N,) float32
    yaw: np.ndarray  # (N,) float32
    polyline: np.ndarray  # (N,) int64, index of the source polyline (0..P-1)

    def __len__(self) -> int:
        return int(self.x.shape[0])


def run_starts(ids: np.ndarray) -> np.ndarray:
    """(N,) bool: True where a run of equal ids begins."""
    starts = np.ones(ids.shape[0], dtype=bool)
    starts[1:] = ids[1:] != ids[:-1]
    return starts


def polyline_segments(points: np.ndarray, starts: np.ndarray, epsilon: float, max_length: float) -> Segments:
    """RDP + rectangles for polylines stored back to back.

    points: (N, 2); starts: (N,) bool (first point of each polyline).
    A polyline with a single point gives one zero-length segment at that point.
    """
    if points.shape[0] == 0:
        empty = np.zeros(0, np.float32)
        return Segments(empty, empty, empty, empty, np.zeros(0, np.int64))
    pts = points.astype(np.float64)
    poly = np.cumsum(starts) - 1  # (N,) polyline index
    kept = np.flatnonzero(rdp_keep(pts, starts, epsilon))  # (K,)
    same = poly[kept[:-1]] == poly[kept[1:]]
    a_idx, b_idx = kept[:-1][same], kept[1:][same]
    # Single-point polylines: a kept point that starts and ends its polyline.
    ends = np.roll(starts, -1)
    ends[-1] = True
    single = kept[starts[kept] & ends[kept]]
    a_idx = np.concatenate([a_idx, single])
    b_idx = np.concatenate([b_idx, single])
    order = np.argsort(a_idx, kind="stable")
    a, b = pts[a_idx[order]], pts[b_idx[order]]
    src = poly[a_idx[order]]
    delta = b - a
    length = np.hypot(delta[:, 0], delta[:, 1])
    pieces = np.ones(length.shape, dtype=np.int64)
    if max_length > 0:
        pieces = np.maximum(1, np.ceil(length / max_length - 1e-9).astype(np.int64))
    owner = np.repeat(np.arange(length.shape[0]), pieces)
    q = np.arange(owner.shape[0]) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    frac0 = q / pieces[owner]
    frac1 = (q + 1) / pieces[owner]
    p0 = a[owner] + frac0[:, None] * delta[owner]
    p1 = a[owner] + frac1[:, None] * delta[owner]
    centre = 0.5 * (p0 + p1)
    return Segments(
        x=centre[:, 0].astype(np.float32),
        y=centre[:, 1].astype(np.float32),
        length=(length[owner] / pieces[owner]).astype(np.float32),
        yaw=np.arctan2(delta[owner, 1], delta[owner, 0]).astype(np.float32),
        polyline=src[owner].astype(np.int64),
    )


def route_segments(s: WomdScenario, cfg: SegmentConfig) -> tuple[Segments, float]:
    """The SDC's logged route as rectangles, and the route width (SDC mean width over valid steps).

    Zero-length segments (an SDC that never moves) take the SDC's current bbox yaw.
    """
    sdc = s.sdc_index
    valid = s.valid[sdc]
    xy = np.stack([s.tracks["x"][sdc][valid], s.tracks["y"][sdc][valid]], axis=-1)
    starts = np.zeros(xy.shape[0], dtype=bool)
    starts[:1] = True
    segs = polyline_segments(xy, starts, cfg.route_epsilon, cfg.max_segment_length)
    current_yaw = np.float32(s.tracks["bbox_yaw"][sdc, CURRENT_STEP])
    yaw = np.where(segs.length > 0, segs.yaw, current_yaw).astype(np.float32)
    width = float(np.mean(s.tracks["width"][sdc][valid], dtype=np.float64))
    return Segments(segs.x, segs.y, segs.length, yaw, segs.polyline), width


def road_edge_segments(s: WomdScenario, cfg: SegmentConfig) -> tuple[Segments, np.ndarray, np.ndarray]:
    """Road edges (types 15/16, valid points) as rectangles.

    Returns (segments, source polyline id (N,) int64, roadgraph type (N,) int64).
    A polyline is a run of consecutive selected points with the same roadgraph id.
    """
    selected = np.flatnonzero(s.rg_valid & np.isin(s.rg_type, ROAD_EDGE_TYPES))
    ids = s.rg_id[selected]
    starts = run_starts(ids)
    starts[1:] |= np.diff(selected) != 1  # a gap in the point sequence also starts a polyline
    segs = polyline_segments(s.rg_xyz[selected, :2], starts, cfg.edge_epsilon, cfg.max_segment_length)
    first_point = selected[starts]  # (P,) roadgraph index of each polyline's first point
    return segs, s.rg_id[first_point][segs.polyline], s.rg_type[first_point][segs.polyline]
