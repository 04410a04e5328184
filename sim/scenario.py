"""Batched scenario tensors: the layout the simulator, tokeniser and metrics read.

B scenarios, A object slots, T = 91 steps (t = 10 is the current step), R roadgraph points,
L traffic-light slots, S route segments, E road-edge segments. Padding is always an explicit
boolean mask; padded entries hold zeros. Units: metres, seconds, radians, m/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch

from sim.tree import tree_map

# The WOMD step layout, declared once: 91 steps at 10 Hz, t = 10 is the current step, and closed-loop
# episodes control t = 11..90.
NUM_PAST = 10  # steps before the current one
NUM_FUTURE = 80  # steps after it
NUM_STEPS = NUM_PAST + 1 + NUM_FUTURE  # 91
CURRENT_STEP = NUM_PAST  # index of the current step in the 91-step arrays
LAST_STEP = NUM_STEPS - 1  # 90
DT = 0.1  # s between steps


class ObjectType(IntEnum):
    """WOMD `state/type`; empty slots hold -1 in the records (and UNSET after loading)."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class RoadType(IntEnum):
    """WOMD `roadgraph_samples/type` (SPEC §1)."""

    LANE_UNDEFINED = 0
    LANE_FREEWAY = 1
    LANE_SURFACE_STREET = 2
    LANE_BIKE = 3
    ROAD_LINE_UNKNOWN = 5
    BROKEN_SINGLE_WHITE = 6
    SOLID_SINGLE_WHITE = 7
    SOLID_DOUBLE_WHITE = 8
    BROKEN_SINGLE_YELLOW = 9
    BROKEN_DOUBLE_YELLOW = 10
    SOLID_SINGLE_YELLOW = 11
    SOLID_DOUBLE_YELLOW = 12
    PASSING_DOUBLE_YELLOW = 13
    ROAD_EDGE_UNKNOWN = 14
    ROAD_EDGE_BOUNDARY = 15
    ROAD_EDGE_MEDIAN = 16
    STOP_SIGN = 17
    CROSSWALK = 18
    SPEED_BUMP = 19
    DRIVEWAY = 20  # WOMD v1.2+ (Scenario protos); ecd's number, kept as its own type


LANE_TYPES = (RoadType.LANE_FREEWAY, RoadType.LANE_SURFACE_STREET, RoadType.LANE_BIKE)
# Only boundary and median edges count for offroad (Waymax); "unknown" edges (14) do not.
ROAD_EDGE_TYPES = (RoadType.ROAD_EDGE_BOUNDARY, RoadType.ROAD_EDGE_MEDIAN)


class _TensorTree:
    """`to(device)` for a frozen dataclass whose fields are tensors or nested trees (sim/tree.py)."""

    def to(self, device: torch.device | str, non_blocking: bool = False):
        return tree_map(lambda t: t.to(device, non_blocking=non_blocking), self)


@dataclass(frozen=True)
class Trajectory(_TensorTree):
    """Logged object states per step (the store also keeps timestamps, speed and vel_yaw)."""

    xyz: torch.Tensor  # (B, A, T, 3) float32, box centre [m]
    yaw: torch.Tensor  # (B, A, T) float32, bbox yaw wrapped to [-pi, pi) [rad]
    vel: torch.Tensor  # (B, A, T, 2) float32, velocity (vx, vy) [m/s]
    dims: torch.Tensor  # (B, A, 3) float32, (length, width, height) mean over valid steps [m]
    valid: torch.Tensor  # (B, A, T) bool

    @property
    def speed(self) -> torch.Tensor:
        """(B, A, T) float32: |(vx, vy)| [m/s] (Waymax's speed)."""
        return torch.linalg.vector_norm(self.vel, dim=-1)


@dataclass(frozen=True)
class ObjectMeta(_TensorTree):
    """Per-object constants."""

    object_id: torch.Tensor  # (B, A) int64, -1 in empty slots
    object_type: torch.Tensor  # (B, A) int64: 0 unset, 1 vehicle, 2 pedestrian, 3 cyclist, 4 other
    is_sdc: torch.Tensor  # (B, A) bool
    tracks_to_predict: torch.Tensor  # (B, A) bool
    objects_of_interest: torch.Tensor  # (B, A) bool
    slot_valid: torch.Tensor  # (B, A) bool: valid at some step (and not padding)
    sdc_index: torch.Tensor  # (B,) int64


@dataclass(frozen=True)
class RoadGraph(_TensorTree):
    """Roadgraph samples (WOMD `roadgraph_samples/*`)."""

    xyz: torch.Tensor  # (B, R, 3) float32 [m]
    dir: torch.Tensor  # (B, R, 3) float32, unit direction to the next point, 0 at a polyline's end
    type: torch.Tensor  # (B, R) int64 (SPEC §1 roadgraph types)
    id: torch.Tensor  # (B, R) int64, polyline id
    valid: torch.Tensor  # (B, R) bool


@dataclass(frozen=True)
class TrafficLights(_TensorTree):
    """Traffic-light states per step (L = 0 when the records carry none)."""

    state: torch.Tensor  # (B, T, L) int64 (SPEC §1 states)
    xyz: torch.Tensor  # (B, T, L, 3) float32, stop point [m]
    id: torch.Tensor  # (B, T, L) int64, controlled lane id
    valid: torch.Tensor  # (B, T, L) bool


@dataclass(frozen=True)
class RectSegments(_TensorTree):
    """Static rectangles in world frame: (x, y, width, length, yaw) per segment (SPEC §3)."""

    rect: torch.Tensor  # (B, N, 5) float32: centre x, centre y [m], width [m], length [m], yaw [rad]
    index: torch.Tensor  # (B, N) int64, sequential index within the scenario
    valid: torch.Tensor  # (B, N) bool


@dataclass(frozen=True)
class Scenario(_TensorTree):
    """A batch of scenarios as loaded from the store."""

    scenario_id: tuple[str, ...]  # (B,)
    log: Trajectory
    objects: ObjectMeta
    roadgraph: RoadGraph
    traffic_lights: TrafficLights
    route: RectSegments  # the SDC's logged route (N = S)
    road_edges: RectSegments  # road edges 15/16 (N = E)

    @property
    def batch_size(self) -> int:
        return len(self.scenario_id)

    @property
    def device(self) -> torch.device:
        return self.log.xyz.device
