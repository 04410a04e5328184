"""Batched scenario tensors: the layout the simulator, tokeniser and metrics read.

B scenarios, A object slots, T = 91 steps (t = 10 is the current step), R roadgraph points,
L traffic-light slots, S route segments, E road-edge segments. Padding is always an explicit
boolean mask; padded entries hold zeros. Units: metres, seconds, radians, m/s.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch


class _TensorTree:
    """`to(device)` for a frozen dataclass whose fields are tensors or nested trees."""

    def to(self, device: torch.device | str, non_blocking: bool = False):
        changes = {}
        for f in fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor | _TensorTree):
                changes[f.name] = value.to(device, non_blocking=non_blocking)
        return replace(self, **changes)  # type: ignore[type-var]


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
