"""Step for step against Waymax itself: the per-step SDC metrics Waymax reports on the shared real
WOMD scenario (../shared/data/womd/waymax_reference_a3bb37c25ce56418.json), for the expert and
constant-velocity SDCs under log-replay and Waymax-mode IDM agents; and ecd's own IDM at the end
of a log (object 23 of the same scenario, whose log ends at t = 28)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pipeline.store.ingest_jobs import IngestConfig, run
from pipeline.store.loader import ScenarioStore
from sim.choices import IdmMode
from sim.closed_loop import rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.idm import IdmParams, PathEnd
from sim.overlap import box_corners, boxes_overlap
from sim.planners import ConstantVelocityPlanner, ExpertPlanner

REFERENCE = "waymax_reference_a3bb37c25ce56418.json"
# run key -> (SDC planner, dynamics, agents), as the reference file describes each run
RUNS = {
    "a": ("expert", "bicycle", "log"),
    "b": ("expert", "bicycle", "reactive"),
    "c": ("expert", "delta", "log"),
    "d": ("constant-velocity", "bicycle", "log"),
    "e": ("constant-velocity", "bicycle", "reactive"),
    "d_vel": ("constant-velocity", "delta", "log"),  # delta constant velocity keeps the t = 10 velocity vector
    "e_vel": ("constant-velocity", "delta", "reactive"),
}


@pytest.fixture(scope="module")
def reference(womd_sample):
    return json.loads((womd_sample.parent / REFERENCE).read_text())


@pytest.fixture(scope="module")
def scenario(womd_sample, tmp_path_factory):
    store = tmp_path_factory.mktemp("wref") / "store"
    run(IngestConfig(sources=(str(womd_sample),), out=store, split="val"))
    reader = ScenarioStore(store)
    return reader.load("val", reader.ids("val"))


def _planner(name: str, dynamics: str):
    return ExpertPlanner(dynamics) if name == "expert" else ConstantVelocityPlanner(dynamics)


def _partners(sim: Simulator, r) -> dict[int, list[int]]:
    """t -> the object slots the SDC overlaps at t (from the recorded poses)."""
    tr, s = r.trace, int(sim.sdc[0])
    out = {}
    for k in range(1, tr.xyz.shape[2]):
        xyz, yaw, valid = tr.xyz[0, :, k], tr.yaw[0, :, k], tr.valid[0, :, k]
        corners = box_corners(xyz[:, 0], xyz[:, 1], yaw, sim.length[0], sim.width[0])
        hit = boxes_overlap(corners[s][None].expand_as(corners), corners) & valid
        hit[s] = False
        if hit.any():
            out[int(tr.t[0, k])] = torch.nonzero(hit)[:, 0].tolist()
    return out


@pytest.mark.parametrize("key", list(RUNS))
def test_every_step_matches_waymax(reference, scenario, key):
    planner, dynamics, agents = RUNS[key]
    want = reference["runs"][key]
    sim = Simulator(scenario, SimConfig(dynamics=dynamics, agents=agents, idm=IdmParams.waymax(), end_on_arrival=False))
    r = rollout(sim, _planner(planner, dynamics), record=True)
    steps = want["per_step"]
    assert r.steps["t"][0].tolist() == steps["t"][1:]  # t = 11..90
    assert r.steps["overlap"][0].int().tolist() == steps["overlap"][1:]
    assert r.steps["offroad"][0].int().tolist() == steps["offroad"][1:]
    divergence = torch.tensor(steps["log_divergence_m"][1:])
    assert torch.allclose(r.steps["log_divergence"][0].double(), divergence.double(), atol=1e-5)
    partners = {int(t): v for t, v in want["overlap_partners_by_t"].items()}
    assert _partners(sim, r) == partners


def test_the_headline_numbers_of_the_issue(reference):
    b, e = reference["runs"]["b"], reference["runs"]["e"]
    partners = {p for ps in b["overlap_partners_by_t"].values() for p in ps}
    assert b["overlap_t"] == list(range(77, 89)) and partners == {32}
    assert e["overlap_steps"] == 42 and e["first_overlap_t"] == 47


def _object_23(scenario, idm: IdmParams):
    """Speeds of object 23 between recorded steps (S,) [m/s], its validity (S + 1,), and the steps t."""
    sim = Simulator(scenario, SimConfig(dynamics="bicycle", agents="reactive", idm=idm, end_on_arrival=False))
    assert bool(sim.idm_mask[0, 23])
    r = rollout(sim, ExpertPlanner("bicycle"), record=True)
    xy, valid, t = r.trace.xyz[0, 23, :, :2], r.trace.valid[0, 23], r.trace.t[0]
    return torch.linalg.vector_norm(torch.diff(xy, dim=0), dim=-1) / 0.1, valid, t


@pytest.mark.slow  # seconds: left out of the quick tier
def test_ecd_idm_at_the_end_of_a_log(scenario):
    """Object 23's log ends at t = 23; ecd's IDM, a little slower than the log, passes the end of
    its path at t = 28 at about 7 m/s. What happens then is `path_end`."""
    assert int(torch.nonzero(scenario.log.valid[0, 23])[-1]) == 23
    end = 28 - 10  # record index of t = 28; speeds[k] is the speed from t = 10 + k to 11 + k
    # stop (ecd before issue 11): from ~7 m/s to a standstill at once, then a phantom obstacle
    speeds, valid, _ = _object_23(scenario, IdmParams.ecd(path_end=PathEnd.STOP))
    assert speeds[end - 2] > 6.0 and speeds[end - 1] < 3.0 and speeds[end:].abs().max() < 1e-4 and valid.all()
    # leave (ecd's default): it drives to the end of its path, then drops out for good, like the log
    speeds, valid, _ = _object_23(scenario, IdmParams.ecd())
    assert valid[:end].all() and not valid[end:].any() and speeds[: end - 1].min() > 5.0
    # brake: past the end it slows at b = 4 m/s² (IDM may brake harder for a lead), and stays
    speeds, valid, _ = _object_23(scenario, IdmParams.ecd(path_end=PathEnd.BRAKE))
    slowing = -torch.diff(speeds[end : end + 3]) / 0.1  # (the step across the end averages two speeds)
    assert valid.all() and torch.allclose(slowing, torch.full_like(slowing, 4.0), atol=0.05)
    # continue: it keeps going past its path at the IDM speed (free road: accelerating)
    speeds, valid, _ = _object_23(scenario, IdmParams.ecd(path_end=PathEnd.CONTINUE))
    assert valid.all() and (torch.diff(speeds[end - 1 : end + 3]) > 0).all()


def test_modes_by_name():
    assert IdmParams.for_mode("waymax") == IdmParams()
    assert IdmParams.for_mode(IdmMode.ECD).path_end is PathEnd.LEAVE
    with pytest.raises(ValueError):
        IdmParams(path_end="stop")  # tangent following always continues past the log


def _numpy_signed_distance(q: np.ndarray, xyz: np.ndarray, d: np.ndarray, ids: np.ndarray) -> float:
    """Waymax's signed distance for one point q (3,) against road-edge points (E, 3), written
    out in NumPy: nearest by the z-weighted distance, 2-D magnitude, sign from the cross product
    with the nearest point's or (same polyline, smaller) the previous point's direction."""
    i = int(np.argmin((((xyz - q) * np.array([1.0, 1.0, 2.0])) ** 2).sum(-1)))
    j = max(i - 1, 0)
    v = q[:2] - xyz[i, :2]
    cross = v[0] * d[i, 1] - v[1] * d[i, 0]
    cross_prev = v[0] * d[j, 1] - v[1] * d[j, 0]
    if ids[i] == ids[j] and cross_prev < cross:
        cross = cross_prev
    return float(np.sign(cross) * np.hypot(*v))


def test_offroad_magnitude_on_the_real_roadgraph(scenario):
    """The signed distance's magnitude (not only its sign) follows Waymax's formula on the real
    scenario's road edges, for points around the SDC's logged path at heights off the map's."""
    from sim.offroad import road_edge_mask, signed_distance

    rg = scenario.roadgraph
    edge, prev_same = road_edge_mask(rg.type, rg.id, rg.valid)
    rng = np.random.default_rng(0)
    sdc = int(scenario.objects.sdc_index[0])
    path = scenario.log.xyz[0, sdc][scenario.log.valid[0, sdc]].double().numpy()  # (T, 3)
    q = path[rng.integers(0, len(path), 300)] + rng.normal(0, [6.0, 6.0, 1.5], (300, 3))
    got = signed_distance(torch.tensor(q)[None], rg.xyz.double(), rg.dir.double(), edge, prev_same)[0].numpy()
    keep = edge[0].numpy()
    xyz, d, ids = (t[0].double().numpy()[keep] for t in (rg.xyz, rg.dir, rg.id))
    want = np.array([_numpy_signed_distance(p, xyz, d, ids) for p in q])
    assert (want > 0).any() and (want < 0).any()
    np.testing.assert_allclose(got, want, atol=1e-9)
