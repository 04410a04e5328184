"""Cut WOMD scenarios out of a SUMO traffic log: SDC windows, object selection, quality gate.

A scenario is 91 steps (10 past, current, 80 future) around one SDC (a passenger car valid at
every step), with the objects nearest to the SDC at the current step (at most 127 besides the
SDC), the roadgraph cropped to what the scenario can reach, and up to 16 signal slots.
The quality gate drops a scenario whose SDC box overlaps another object's box, or leaves the
drivable area with any of its four corners, at any step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
import torch

from pipeline.synth.roadgraph import SynthRoadgraph
from pipeline.synth.traffic import TrafficLog
from pipeline.womd.features import TL_FLOAT_FIELDS, TL_INT_FIELDS, TRACK_FLOAT_FIELDS, WomdScenario
from sim.intention import INTENTIONS, classify
from sim.overlap import box_corners as sim_box_corners
from sim.overlap import boxes_overlap as sim_boxes_overlap
from sim.scenario import CURRENT_STEP, LANE_TYPES, NUM_STEPS, ObjectType

MANOEUVRES = ("stationary", "left_turn", "right_turn", "lane_change", "stop", "slow", "straight")
_STEP_MICROS = 100_000


@dataclass(frozen=True)
class WindowConfig:
    """How scenarios are cut from one simulation run. Lengths in metres, times in seconds."""

    warmup_s: float = 40.0  # let traffic fill the network before the first window
    window_spacing_s: float = 10.0  # start times of successive windows
    windows_per_run: int = 8
    sdcs_per_window: int = 3  # different SDCs in the same time window (each its own scenario)
    sdc_attempts_per_window: int = 6  # candidates tried per window (gate drops count against it)
    object_slots: int = 128  # SDC included (WOMD: 128)
    object_radius: float = 80.0  # objects farther from the SDC at the current step are left out
    crop_margin: float = 60.0  # roadgraph radius = farthest SDC displacement + margin
    min_crop_radius: float = 80.0
    light_slots: int = 16  # WOMD: 16


@dataclass
class CutResult:
    scenarios: list[WomdScenario]
    labels: list[dict]  # per scenario: id, family, manoeuvre, ... (the synth summary)
    dropped_overlap: int
    dropped_offroad: int
    windows_without_sdc: int


# --------------------------------------------------------------------------- geometry


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes (numpy in and out; the geometry is sim.overlap's)."""
    t = [torch.as_tensor(np.asarray(v, dtype=np.float64)) for v in (x, y, yaw, length, width)]
    t[3], t[4] = torch.broadcast_to(t[3], t[0].shape), torch.broadcast_to(t[4], t[0].shape)
    return sim_box_corners(*t).numpy()


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of box corners a, b (..., 4, 2): True where they overlap (> 0 area)."""
    return sim_boxes_overlap(
        torch.tensor(np.asarray(a)), torch.tensor(np.asarray(b))
    ).numpy()  # copies: inputs may be read-only views


# --------------------------------------------------------------------------- manoeuvres


def manoeuvre(speed: np.ndarray, yaw: np.ndarray, lanes: list[str]) -> str:
    """Label of the SDC's behaviour from the current step to the end (speed, yaw: (T,))."""
    v = speed[CURRENT_STEP:]
    if v.max() < 0.5:
        return "stationary"
    heading = np.unwrap(yaw[CURRENT_STEP:].astype(np.float64))
    turn = heading[-1] - heading[0]
    if turn > 0.6:
        return "left_turn"
    if turn < -0.6:
        return "right_turn"
    edges = [lane.rsplit("_", 1)[0] for lane in lanes[CURRENT_STEP:]]
    for prev, cur, e0, e1 in zip(lanes[CURRENT_STEP:-1], lanes[CURRENT_STEP + 1 :], edges[:-1], edges[1:], strict=True):
        if prev != cur and e0 == e1 and not e0.startswith(":"):
            return "lane_change"
    if v.min() < 0.5:
        return "stop"
    if v.mean() < 3.0:
        return "slow"
    return "straight"


def sdc_path_intention(log: TrafficLog, steps: np.ndarray, sdc: int) -> str:
    """The evaluation's intention class (sim/intention.py) of the SDC's path over the window."""
    xy = np.stack([log.x[steps, sdc], log.y[steps, sdc]], -1).astype(np.float64)[None]
    yaw = log.yaw[steps, sdc].astype(np.float64)[None]
    code = classify(torch.from_numpy(xy), torch.from_numpy(yaw), torch.from_numpy(log.valid[steps, sdc][None]))
    return INTENTIONS[int(code[0])]


# --------------------------------------------------------------------------- cutting


def _gate(log: TrafficLog, sdc: int, steps: np.ndarray, others: np.ndarray, drivable) -> str | None:
    """'overlap', 'offroad' or None (passes) for SDC `sdc` over `steps` against objects `others`."""
    x, y, yaw = log.x[steps], log.y[steps], log.yaw[steps]  # (T, K)
    length, width = log.dims[:, 0], log.dims[:, 1]
    sdc_box = box_corners(x[:, sdc], y[:, sdc], yaw[:, sdc], length[sdc], width[sdc])  # (T, 4, 2)
    if not shapely.intersects_xy(drivable, sdc_box[..., 0].ravel(), sdc_box[..., 1].ravel()).all():
        return "offroad"
    if others.size:
        boxes = box_corners(x[:, others], y[:, others], yaw[:, others], length[others], width[others])  # (T, O, 4, 2)
        both = log.valid[steps][:, others]  # (T, O)
        hit = boxes_overlap(np.broadcast_to(sdc_box[:, None], boxes.shape), boxes) & both
        if hit.any():
            return "overlap"
    return None


def _select_objects(log: TrafficLog, sdc: int, steps: np.ndarray, cfg: WindowConfig) -> np.ndarray:
    """Objects (log indices) nearest to the SDC at the current step, at most object_slots - 1."""
    valid = log.valid[steps]  # (T, K)
    present = valid.any(axis=0)
    present[sdc] = False
    cand = np.flatnonzero(present)
    # Position at the current step if valid there, else at the object's first valid step.
    first = np.where(valid[CURRENT_STEP, cand], CURRENT_STEP, valid[:, cand].argmax(axis=0))
    px, py = log.x[steps[first], cand], log.y[steps[first], cand]
    sx, sy = log.x[steps[CURRENT_STEP], sdc], log.y[steps[CURRENT_STEP], sdc]
    dist = np.hypot(px - sx, py - sy)
    near = dist <= cfg.object_radius
    order = np.lexsort((cand[near], dist[near]))  # by distance, ties by index: deterministic
    return cand[near][order][: cfg.object_slots - 1]


def _scenario(
    log: TrafficLog, roadgraph: SynthRoadgraph, sdc: int, others: np.ndarray, steps: np.ndarray,
    scenario_id: str, rng: np.random.Generator, cfg: WindowConfig,
) -> WomdScenario:  # fmt: skip
    n = others.size + 1
    slot_of_sdc = int(rng.integers(1, n)) if n > 1 else 0  # real WOMD files never put the SDC in slot 0
    members = np.insert(others, slot_of_sdc, sdc)  # (n,) log index per slot
    a = cfg.object_slots
    valid = np.zeros((a, NUM_STEPS), bool)
    valid[:n] = log.valid[steps][:, members].T
    tracks = {name: np.full((a, NUM_STEPS), -1.0, np.float32) for name in TRACK_FLOAT_FIELDS}

    def put(name: str, values: np.ndarray) -> None:  # values (T, n)
        tracks[name][:n] = np.where(valid[:n], values.T, -1.0)

    yaw = log.yaw[steps][:, members]
    vx, vy = log.vx[steps][:, members], log.vy[steps][:, members]
    speed = np.hypot(vx, vy)
    put("x", log.x[steps][:, members])
    put("y", log.y[steps][:, members])
    put("z", np.zeros_like(yaw))
    put("bbox_yaw", yaw)
    put("vel_yaw", np.where(speed > 0.1, np.arctan2(vy, vx), yaw))
    put("speed", speed)
    put("velocity_x", vx)
    put("velocity_y", vy)
    for k, name in enumerate(("length", "width", "height")):
        put(name, np.broadcast_to(log.dims[members, k], yaw.shape))
    object_id = np.full(a, -1.0, np.float32)
    object_id[:n] = members + 1
    object_type = np.full(a, -1.0, np.float32)
    object_type[:n] = log.womd_type[members]
    is_sdc = np.zeros(a, np.int64)
    is_sdc[slot_of_sdc] = 1
    ttp, ooi = _interesting(log, members, slot_of_sdc, steps, a)
    timestamps = np.where(valid, (np.arange(NUM_STEPS) * _STEP_MICROS)[None], -1).astype(np.int64)

    centre = np.array([log.x[steps[CURRENT_STEP], sdc], log.y[steps[CURRENT_STEP], sdc]], np.float64)
    reach = np.hypot(log.x[steps, sdc] - centre[0], log.y[steps, sdc] - centre[1]).max()
    cropped = roadgraph.crop(centre, max(cfg.min_crop_radius, float(reach) + cfg.crop_margin))
    tl = _lights(log, cropped, steps, centre, max(cfg.min_crop_radius, float(reach) + cfg.crop_margin), cfg)
    return WomdScenario(
        scenario_id=scenario_id, object_id=object_id, object_type=object_type, is_sdc=is_sdc,
        tracks_to_predict=ttp, objects_of_interest=ooi, difficulty_level=None, tracks=tracks, valid=valid,
        timestamp_micros=timestamps, rg_xyz=cropped.xyz.astype(np.float32), rg_dir=cropped.dir.astype(np.float32),
        rg_id=cropped.id.astype(np.int64), rg_type=cropped.type.astype(np.int64),
        rg_valid=np.ones(len(cropped.id), bool), tl=tl,
        tl_timestamp_micros=(np.arange(NUM_STEPS) * _STEP_MICROS).astype(np.int64),
    )  # fmt: skip


def _interesting(log: TrafficLog, members: np.ndarray, sdc_slot: int, steps: np.ndarray, a: int):
    """tracks_to_predict: SDC + up to 7 nearest moving road users valid at every step.
    objects_of_interest: up to 2 objects that come within 10 m of the SDC in the future."""
    ttp = np.zeros(a, np.int64)
    ooi = np.zeros(a, np.int64)
    ttp[sdc_slot] = 1
    x, y = log.x[steps][:, members], log.y[steps][:, members]  # (T, n)
    valid = log.valid[steps][:, members]
    d = np.hypot(x - x[:, sdc_slot : sdc_slot + 1], y - y[:, sdc_slot : sdc_slot + 1])
    d = np.where(valid, d, np.inf)
    d[:, sdc_slot] = np.inf
    full = valid.all(axis=0) & (log.speed[steps][:, members].max(axis=0) > 1.0)
    full &= np.isin(log.womd_type[members], (ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST))
    now = d[CURRENT_STEP]
    for slot in np.flatnonzero(full)[np.argsort(now[full], kind="stable")][:7]:
        ttp[slot] = 1
    future_min = d[CURRENT_STEP:].min(axis=0)
    for slot in np.argsort(future_min, kind="stable")[:2]:
        if future_min[slot] < 10.0:
            ooi[slot] = 1
    return ttp, ooi


def _lights(log: TrafficLog, rg: SynthRoadgraph, steps: np.ndarray, centre: np.ndarray, radius: float, cfg):
    """(T, 16) WOMD traffic-light arrays for the signal lanes nearest to the SDC."""
    t, slots = NUM_STEPS, cfg.light_slots
    tl = {n: np.full((t, slots), -1, np.int64) for n in TL_INT_FIELDS}
    tl.update({n: np.full((t, slots), -1.0, np.float32) for n in TL_FLOAT_FIELDS})
    tl["valid"][:] = 0
    if not log.signal_lanes:
        return tl
    stops = np.stack([s.stop_point for s in log.signal_lanes]).astype(np.float64)  # (L, 3)
    dist = np.hypot(stops[:, 0] - centre[0], stops[:, 1] - centre[1])
    chosen = [i for i in np.argsort(dist, kind="stable") if dist[i] <= radius][:slots]
    lane_pts = np.isin(rg.type, LANE_TYPES)
    for slot, i in enumerate(chosen):
        tl["state"][:, slot] = log.signals[steps, i]
        tl["valid"][:, slot] = 1
        tl["x"][:, slot], tl["y"][:, slot], tl["z"][:, slot] = stops[i]
        if lane_pts.any():  # the controlled lane: the cropped lane-centre polyline ending nearest the stop point
            pts = rg.xyz[lane_pts, :2]
            nearest = np.argmin(np.hypot(pts[:, 0] - stops[i, 0], pts[:, 1] - stops[i, 1]))
            tl["id"][:, slot] = rg.id[lane_pts][nearest]
    return tl


def cut_scenarios(
    log: TrafficLog, roadgraph: SynthRoadgraph, *, family: str, split: str, run: int, seed: int, cfg: WindowConfig
) -> CutResult:
    """All scenarios of one simulation run, in window order (deterministic in (log, seed, run))."""
    rng = np.random.default_rng([seed, run, 0x5C])
    result = CutResult([], [], 0, 0, 0)
    used: set[int] = set()
    is_car = np.array([c == "passenger" for c in log.vclass], bool)
    for w in range(cfg.windows_per_run):
        start = round((cfg.warmup_s + w * cfg.window_spacing_s) / log.dt)
        steps = np.arange(start, start + NUM_STEPS)
        if steps[-1] >= log.num_steps:
            break
        whole = log.valid[steps].all(axis=0) & is_car
        candidates = [k for k in np.flatnonzero(whole) if k not in used]
        if not candidates:
            result.windows_without_sdc += 1
            continue
        order = rng.permutation(len(candidates))
        made = 0
        for attempt in order[: cfg.sdc_attempts_per_window]:
            if made == cfg.sdcs_per_window:
                break
            sdc = int(candidates[attempt])
            others = _select_objects(log, sdc, steps, cfg)
            verdict = _gate(log, sdc, steps, others, roadgraph.drivable)
            if verdict == "overlap":
                result.dropped_overlap += 1
                continue
            if verdict == "offroad":
                result.dropped_offroad += 1
                continue
            used.add(sdc)
            scenario_id = f"synth-{split}-{family}-{run:04d}-{w:02d}-{made}"
            made += 1
            result.scenarios.append(_scenario(log, roadgraph, sdc, others, steps, scenario_id, rng, cfg))
            lanes = [log.lane_ids[i] if i >= 0 else "" for i in log.lane[steps, sdc]]
            result.labels.append({
                "scenario_id": scenario_id, "family": family, "split": split, "run": run, "window": w,
                "manoeuvre": manoeuvre(log.speed[steps, sdc], log.yaw[steps, sdc], lanes),
                "intention": sdc_path_intention(log, steps, sdc),
                "num_objects": int(others.size + 1),
                "sdc_speed_current": float(log.speed[steps[CURRENT_STEP], sdc]),
            })  # fmt: skip
    return result
