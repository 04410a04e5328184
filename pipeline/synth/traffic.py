"""Run SUMO (libsumo, in-process) and record every vehicle and person at every step.

SUMO conventions converted here to WOMD's (SPEC §1):
- SUMO's position is the centre of the front bumper (vehicles; a person's front likewise);
  WOMD wants the box centre: centre = front − (length / 2)·(cos yaw, sin yaw).
- SUMO's angle is in degrees clockwise from north (+y); WOMD's yaw is radians counter-clockwise
  from +x: yaw = wrap(π/2 − radians(angle)).
- Velocity is the box centre's geometric velocity, as a tracker would estimate it (WOMD's are
  estimates too): the central difference of centre positions, one-sided at a track's ends.
  SUMO's own speed is a lane-coordinate speed; on curved multi-lane edges SUMO gives all lanes
  one length, so it differs from the geometric speed by up to ~25 % (SUMO docs,
  "Length-Geometry-mismatch"), and logs built from it are not kinematically consistent.
Lane changes take `lane_change_duration_s` (SUMO's continuous lane change), so positions never
jump sideways, and SUMO turns the vehicle's angle with the lateral motion.
"""

from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.synth.roadgraph import SignalLane, womd_signal_state
from pipeline.util.input_error import InputError
from sim.scenario import DT, ObjectType

# WOMD object types (SPEC §1).
_HEIGHT = {"passenger": 1.5, "truck": 3.4, "bus": 3.1, "bicycle": 1.7, "pedestrian": 1.75}  # m


@dataclass(frozen=True)
class SimulationConfig:
    """How SUMO runs. Times in seconds."""

    duration_s: float = 180.0  # simulated time recorded from t = 0
    step_length_s: float = DT  # WOMD's 10 Hz
    lane_change_duration_s: float = 3.0  # continuous lane changes (no sideways jumps)
    seed: int = 0  # SUMO's --seed


@dataclass
class TrafficLog:
    """K objects over S steps; step s holds the state at simulation time s·dt (SUMO's FCD time)."""

    ids: list[str]  # (K,) SUMO ids
    vclass: list[str]  # (K,) SUMO vehicle class ("pedestrian" for persons)
    womd_type: np.ndarray  # (K,) int64
    dims: np.ndarray  # (K, 3) float32 length, width, height [m]
    x: np.ndarray  # (S, K) float32 box centre [m]
    y: np.ndarray  # (S, K) float32
    yaw: np.ndarray  # (S, K) float32 [rad], CCW from +x, in [-pi, pi)
    speed: np.ndarray  # (S, K) float32, SUMO's lane-coordinate speed [m/s]
    vx: np.ndarray  # (S, K) float32, geometric velocity of the box centre [m/s]
    vy: np.ndarray  # (S, K) float32
    valid: np.ndarray  # (S, K) bool: in the simulation at that step
    lane: np.ndarray  # (S, K) int32 index into lane_ids, -1 for persons / unknown
    lane_ids: list[str]
    signals: np.ndarray  # (S, L) int64 WOMD signal state per entry of signal_lanes
    signal_lanes: list[SignalLane]
    dt: float

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[0])


def sumo_to_womd_pose(front_x, front_y, angle_deg, length):
    """SUMO front-bumper position and compass angle -> WOMD box centre and yaw (vectorised).

    Returns (x, y, yaw) with yaw = wrap(pi/2 - radians(angle)) in [-pi, pi).
    """
    yaw = (np.pi / 2 - np.radians(np.asarray(angle_deg, dtype=np.float64)) + np.pi) % (2 * np.pi) - np.pi
    half = 0.5 * np.asarray(length, dtype=np.float64)
    return (
        np.asarray(front_x, np.float64) - half * np.cos(yaw),
        np.asarray(front_y, np.float64) - half * np.sin(yaw),
        yaw,
    )


def _libsumo():
    # libsumo prints a harmless warning about pyarrow's version when imported; keep stderr clean.
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        import libsumo
    return libsumo


def simulate(
    net_path: Path,
    route_files: list[Path],
    additional_files: list[Path],
    signal_lanes: list[SignalLane],
    cfg: SimulationConfig,
    sumo_binary: str,
    fcd_output: Path | None = None,
) -> TrafficLog:
    """Run SUMO for cfg.duration_s and record all objects. InputError with SUMO's message on failure.

    `fcd_output` additionally writes SUMO's own floating-car-data XML (raw front positions and
    angles), used by tests as an independent reference for the conversion.
    """
    ls = _libsumo()
    args = [
        sumo_binary, "-n", str(net_path), "--step-length", str(cfg.step_length_s), "--seed", str(cfg.seed),
        "--lanechange.duration", str(cfg.lane_change_duration_s), "--no-step-log", "true",
        "--no-warnings", "true", "--collision.action", "warn", "--time-to-teleport", "-1",
        "--begin", "0", "--end", str(cfg.duration_s + cfg.step_length_s),
    ]  # fmt: skip
    if route_files:
        args += ["-r", ",".join(str(p) for p in route_files)]
    if additional_files:
        args += ["-a", ",".join(str(p) for p in additional_files)]
    if fcd_output is not None:
        args += ["--fcd-output", str(fcd_output), "--precision", "6"]
    try:
        ls.start(args)
    except Exception as exc:  # libsumo raises its own TraCIException
        raise InputError(
            f"SUMO failed to start on {net_path}: {str(exc).splitlines()[0] if str(exc) else exc}"
        ) from None
    v_vars = (ls.VAR_POSITION, ls.VAR_ANGLE, ls.VAR_SPEED, ls.VAR_LANE_ID)
    p_vars = (ls.VAR_POSITION, ls.VAR_ANGLE, ls.VAR_SPEED)
    index: dict[str, int] = {}
    ids: list[str] = []
    vclass: list[str] = []
    dims: list[tuple[float, float, float]] = []
    lane_index: dict[str, int] = {}
    rows: list[tuple[int, int, float, float, float, float, int]] = []  # step, k, fx, fy, angle, speed, lane
    tls_ids = sorted({s.tls_id for s in signal_lanes})
    sig_rows: list[list[int]] = []  # (S, L) one row per step
    steps = round(cfg.duration_s / cfg.step_length_s)
    try:
        for step in range(steps):
            ls.simulationStep()
            for vid in ls.simulation.getDepartedIDList():
                ls.vehicle.subscribe(vid, v_vars)
                _register(index, ids, vid)
                vclass.append(ls.vehicle.getVehicleClass(vid))
                dims.append((ls.vehicle.getLength(vid), ls.vehicle.getWidth(vid), _HEIGHT.get(vclass[-1], 1.6)))
            for pid in ls.simulation.getDepartedPersonIDList():
                ls.person.subscribe(pid, p_vars)
                _register(index, ids, pid)
                vclass.append("pedestrian")
                dims.append((ls.person.getLength(pid), ls.person.getWidth(pid), _HEIGHT["pedestrian"]))
            for vid, r in ls.vehicle.getAllSubscriptionResults().items():
                lane = lane_index.setdefault(r[ls.VAR_LANE_ID], len(lane_index))
                (fx, fy) = r[ls.VAR_POSITION]
                rows.append((step, index[vid], fx, fy, r[ls.VAR_ANGLE], r[ls.VAR_SPEED], lane))
            for pid, r in ls.person.getAllSubscriptionResults().items():
                (fx, fy) = r[ls.VAR_POSITION]
                rows.append((step, index[pid], fx, fy, r[ls.VAR_ANGLE], r[ls.VAR_SPEED], -1))
            states = {t: ls.trafficlight.getRedYellowGreenState(t) for t in tls_ids}
            sig_rows.append([womd_signal_state(states[s.tls_id][s.link_index]) for s in signal_lanes])
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"SUMO failed while simulating {net_path}: {str(exc).splitlines()[0]}") from None
    finally:
        with contextlib.suppress(Exception):
            ls.close()
    signals = np.asarray(sig_rows, dtype=np.int64).reshape(steps, len(signal_lanes))
    return _assemble(rows, steps, ids, vclass, dims, lane_index, signals, signal_lanes, cfg.step_length_s)


def _register(index: dict[str, int], ids: list[str], oid: str) -> None:
    if oid in index:  # SUMO ids are unique per run; a re-used id would corrupt the tracks
        raise InputError(f"SUMO reported object id {oid!r} twice")
    index[oid] = len(ids)
    ids.append(oid)


def centre_velocity(x, y, yaw, speed, valid, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(vx, vy) (S, K): central differences of (x, y) where both neighbours are valid, one-sided
    differences at a track's ends, speed along the heading for single-step tracks."""
    xy = np.stack([x, y], -1).astype(np.float64)  # (S, K, 2)
    prev_ok = np.zeros_like(valid)
    next_ok = np.zeros_like(valid)
    prev_ok[1:] = valid[1:] & valid[:-1]
    next_ok[:-1] = valid[:-1] & valid[1:]
    back = np.zeros_like(xy)
    fwd = np.zeros_like(xy)
    back[1:] = (xy[1:] - xy[:-1]) / dt
    fwd[:-1] = (xy[1:] - xy[:-1]) / dt
    heading = speed[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    vel = np.where(
        (prev_ok & next_ok)[..., None], 0.5 * (back + fwd),
        np.where(next_ok[..., None], fwd, np.where(prev_ok[..., None], back, heading)),
    )  # fmt: skip
    vel = np.where(valid[..., None], vel, 0.0).astype(np.float32)
    return vel[..., 0], vel[..., 1]


def _assemble(rows, steps, ids, vclass, dims, lane_index, signals, signal_lanes, dt) -> TrafficLog:
    k = len(ids)
    dims_arr = np.asarray(dims, dtype=np.float32).reshape(k, 3)
    shape = (steps, k)
    x, y, yaw, speed = (np.zeros(shape, np.float32) for _ in range(4))
    valid = np.zeros(shape, bool)
    lane = np.full(shape, -1, np.int32)
    if rows:
        r = np.asarray(rows, dtype=np.float64)  # (N, 7)
        s, o = r[:, 0].astype(np.int64), r[:, 1].astype(np.int64)
        cx, cy, cyaw = sumo_to_womd_pose(r[:, 2], r[:, 3], r[:, 4], dims_arr[o, 0])
        x[s, o], y[s, o], yaw[s, o], speed[s, o] = cx, cy, cyaw, r[:, 5]
        valid[s, o] = True
        lane[s, o] = r[:, 6].astype(np.int32)
    womd_type = np.array(
        [
            ObjectType.PEDESTRIAN if c == "pedestrian" else ObjectType.CYCLIST if c == "bicycle" else ObjectType.VEHICLE
            for c in vclass
        ],
        dtype=np.int64,
    )
    lane_ids = [name for name, _ in sorted(lane_index.items(), key=lambda kv: kv[1])]
    vx, vy = centre_velocity(x, y, yaw, speed, valid, dt)
    return TrafficLog(
        ids=ids, vclass=vclass, womd_type=womd_type, dims=dims_arr, x=x, y=y, yaw=yaw, speed=speed, vx=vx, vy=vy,
        valid=valid,
        lane=lane, lane_ids=lane_ids, signals=signals, signal_lanes=signal_lanes, dt=dt,
    )  # fmt: skip
