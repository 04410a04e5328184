"""`ecd synth` end to end: every family, schema after ingest, SUMO conversion, quality gate, determinism."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon
from synthkit import small_synth_config as _small_cfg
from typer.testing import CliRunner

from cli import app
from pipeline.store.loader import ScenarioStore
from pipeline.synth.demand import build_demand
from pipeline.synth.generate import network_seed, synth
from pipeline.synth.networks import FAMILIES, build_network
from pipeline.synth.roadgraph import build_roadgraph, signal_lanes
from pipeline.synth.scenarios import WindowConfig, _gate, box_corners, boxes_overlap, cut_scenarios
from pipeline.synth.sumo import sumo_binary
from pipeline.synth.traffic import SimulationConfig, TrafficLog, simulate, sumo_to_womd_pose
from pipeline.util.input_error import InputError
from pipeline.womd.features import decode_scenario
from pipeline.womd.tfrecord import iter_records
from sim.errors import UserError
from sim.intention import INTENTIONS, sdc_intention
from sim.scenario import CURRENT_STEP

pytestmark = pytest.mark.slow  # SUMO runs

runner = CliRunner()
# Small but complete: one scenario per run, every family in train (fixtures in conftest.py).
SMALL = ["--train", "5", "--val", "2", "--seed", "3"]


def test_every_family_ingests_with_the_womd_schema(synth_dir, synth_store):
    summary = json.loads((synth_dir / "summary.json").read_text())
    assert set(summary["splits"]["train"]["per_family"]) == set(FAMILIES)
    store = ScenarioStore(synth_store)
    ids = store.ids("train")
    assert len(ids) == 5 and {i.split("-")[2] for i in ids} == set(FAMILIES)
    batch = store.load("train", ids)
    assert batch.log.xyz.shape[1:] == (128, 91, 3)
    # Each label's intention class is the evaluator's, computed from the ingested log.
    labels = {lab["scenario_id"]: lab["intention"] for lab in summary["splits"]["train"]["scenarios_list"]}
    assert [labels[i] for i in batch.scenario_id] == [INTENTIONS[int(c)] for c in sdc_intention(batch)]
    assert sum(summary["splits"]["train"]["intentions"].values()) == 5
    # The SDC is valid at every step, is a vehicle, and is not in slot 0.
    b = np.arange(batch.batch_size)
    sdc = batch.objects.sdc_index.numpy()
    assert batch.log.valid.numpy()[b, sdc].all()
    assert (batch.objects.object_type.numpy()[b, sdc] == 1).all() and (sdc > 0).all()
    # Roadgraph: lane centres and road edges in every scenario; dir unit or zero; sized to content.
    for k in range(batch.batch_size):
        valid = batch.roadgraph.valid[k].numpy()
        types = set(batch.roadgraph.type[k].numpy()[valid].tolist())
        assert {15} <= types and types & {1, 2}
        norms = np.linalg.norm(batch.roadgraph.dir[k].numpy()[valid], axis=-1)
        assert np.all((np.abs(norms - 1) < 1e-4) | (norms == 0))
        assert valid.sum() < 20000
    # Objects are the nearest ones to the SDC at t = 10: in slot order (SDC aside) the distances of
    # the objects valid at t = 10 never decrease, and none is farther than the selection radius.
    for k in range(batch.batch_size):
        xy = batch.log.xyz[k, :, CURRENT_STEP, :2].numpy()
        valid_now = batch.log.valid[k, :, CURRENT_STEP].numpy()
        valid_now[sdc[k]] = False
        d = np.hypot(*(xy[valid_now] - xy[sdc[k]]).T)
        assert (np.diff(d) >= -1e-4).all() and (d <= WindowConfig().object_radius + 1e-3).all()


def _rect(x, y, yaw, length, width) -> Polygon:
    return Polygon(box_corners(np.array(x), np.array(y), np.array(yaw), np.array(length), np.array(width)))


def test_boxes_overlap_matches_shapely():
    rng = np.random.default_rng(0)
    n = 3000
    a = rng.uniform([-3, -3, -np.pi, 1, 0.5], [3, 3, np.pi, 6, 3], (n, 5))
    b = rng.uniform([-3, -3, -np.pi, 1, 0.5], [3, 3, np.pi, 6, 3], (n, 5))
    got = boxes_overlap(box_corners(*a.T), box_corners(*b.T))
    want = np.array([_rect(*p).intersection(_rect(*q)).area > 1e-9 for p, q in zip(a, b, strict=True)])
    assert (got == want).all() and 0.2 < want.mean() < 0.8
    # Touching (edge to edge) is not overlap; a sliver of overlap is.
    touch = boxes_overlap(box_corners(*np.array([0, 0, 0, 2, 2.0])), box_corners(*np.array([2, 0, 0, 2, 2.0])))
    sliver = boxes_overlap(box_corners(*np.array([0, 0, 0, 2, 2.0])), box_corners(*np.array([1.999, 0, 0, 2, 2.0])))
    assert not touch and sliver


def _log(x, y, yaw, dims, valid=None) -> TrafficLog:
    steps, k = x.shape
    return TrafficLog(
        ids=[f"o{i}" for i in range(k)], vclass=["passenger"] * k, womd_type=np.ones(k, np.int64),
        dims=np.asarray(dims, np.float32), x=x.astype(np.float32), y=y.astype(np.float32),
        yaw=yaw.astype(np.float32), speed=np.ones_like(x, np.float32),
        vx=np.cos(yaw).astype(np.float32), vy=np.sin(yaw).astype(np.float32),
        valid=np.ones_like(x, bool) if valid is None else valid, lane=np.zeros_like(x, np.int32),
        lane_ids=["e_0"], signals=np.zeros((steps, 0), np.int64), signal_lanes=[], dt=0.1,
    )  # fmt: skip


def test_quality_gate_against_shapely():
    road = shapely.box(-100, -5, 100, 5)
    steps = np.arange(91)
    t = steps * 0.1
    # SDC drives along x; a second car follows 6 m behind (no overlap), a third cuts into it at t = 5 s.
    x = np.stack([t * 10, t * 10 - 6.0, t * 10 + np.where(t >= 5, 1.0, 30.0)], axis=1)
    y = np.zeros_like(x)
    y[:, 2] = np.where(t >= 5, 0.5, 0.0)
    dims = [[4.5, 1.8, 1.5]] * 3
    ok = _log(x[:, :2], y[:, :2], np.zeros_like(x[:, :2]), dims[:2])
    bad = _log(x, y, np.zeros_like(x), dims)
    assert _gate(ok, 0, steps, np.array([1]), road) is None
    assert _gate(bad, 0, steps, np.array([1, 2]), road) == "overlap"
    sdc = _rect(bad.x[60, 0], bad.y[60, 0], 0, 4.5, 1.8)
    assert sdc.intersection(_rect(bad.x[60, 2], bad.y[60, 2], 0, 4.5, 1.8)).area > 0  # shapely agrees
    # Drifting across the road edge: offroad, and shapely sees a corner outside the road.
    drift = _log(x[:, :1], (t * 0.6)[:, None], np.zeros_like(x[:, :1]), dims[:1])
    assert _gate(drift, 0, steps, np.array([], int), road) == "offroad"
    assert not road.covers(_rect(drift.x[-1, 0], drift.y[-1, 0], 0, 4.5, 1.8))


def test_conversion_matches_sumo_raw_output(tmp_path):
    net = build_network("grid", 5, tmp_path / "net")
    demand = build_demand(net, 5, 30.0, tmp_path / "net")
    fcd = tmp_path / "fcd.xml"
    log = simulate(net.net_path, demand.route_files, demand.additional_files, signal_lanes(net.net_path),
                   SimulationConfig(duration_s=30.0, seed=5), sumo_binary("sumo"), fcd_output=fcd)  # fmt: skip
    k = int(np.argmax(log.valid.sum(axis=0) * np.array([c == "passenger" for c in log.vclass])))
    vid, length = log.ids[k], float(log.dims[k, 0])
    raw = [
        (float(step.get("time")), float(v.get("x")), float(v.get("y")), float(v.get("angle")))
        for step in ET.parse(fcd).getroot()
        for v in step.findall("vehicle")
        if v.get("id") == vid
    ]
    assert len(raw) > 50
    checked = 0
    for time_s, fx, fy, angle in raw:
        s = round(time_s / log.dt)  # log step s is the state at time s * dt
        if not 0 <= s < log.num_steps or not log.valid[s, k]:
            continue
        yaw = np.radians(90.0 - angle)
        assert np.cos(log.yaw[s, k] - yaw) == pytest.approx(1.0, abs=1e-6)
        # The box centre sits half a length behind the front bumper, along the heading.
        assert log.x[s, k] + 0.5 * length * np.cos(yaw) == pytest.approx(fx, abs=1e-4)
        assert log.y[s, k] + 0.5 * length * np.sin(yaw) == pytest.approx(fy, abs=1e-4)
        checked += 1
    assert checked > 50
    # Motion is continuous: no sideways jumps larger than what the speed allows.
    moved = np.hypot(np.diff(log.x[:, k]), np.diff(log.y[:, k]))[log.valid[1:, k] & log.valid[:-1, k]]
    assert moved.max() < 40.0 * log.dt
    x, y, yaw = sumo_to_womd_pose(np.array([10.0]), np.array([5.0]), np.array([90.0]), np.array([4.0]))
    assert (x[0], y[0], yaw[0]) == pytest.approx((8.0, 5.0, 0.0))  # heading east: centre 2 m west of the front


def test_scenarios_pass_the_gate_by_independent_check(tmp_path):
    family, seed = "roundabout", network_seed(3, "train", 1)
    net = build_network(family, seed, tmp_path)
    demand = build_demand(net, seed, 60.0, tmp_path)
    rg = build_roadgraph(net.net_path, highway=net.highway)
    log = simulate(net.net_path, demand.route_files, demand.additional_files, signal_lanes(net.net_path),
                   SimulationConfig(duration_s=60.0, seed=1), sumo_binary("sumo"))  # fmt: skip
    cut = cut_scenarios(log, rg, family=family, split="train", run=1, seed=seed,
                        cfg=WindowConfig(warmup_s=20.0, windows_per_run=3))  # fmt: skip
    assert cut.scenarios
    for s in cut.scenarios:
        i = s.sdc_index
        for t in range(91):
            box = _rect(s.tracks["x"][i, t], s.tracks["y"][i, t], s.tracks["bbox_yaw"][i, t],
                        s.tracks["length"][i, t], s.tracks["width"][i, t])  # fmt: skip
            assert rg.drivable.buffer(1e-6).covers(box)
            for j in np.flatnonzero(s.valid[:, t]):
                if j != i:
                    other = _rect(s.tracks["x"][j, t], s.tracks["y"][j, t], s.tracks["bbox_yaw"][j, t],
                                  s.tracks["length"][j, t], s.tracks["width"][j, t])  # fmt: skip
                    assert box.intersection(other).area < 1e-9


def test_same_seed_same_bytes_workers_do_not_matter_and_an_interrupted_synth_resumes(synth_dir, tmp_path, monkeypatch):
    # synth_dir was made in one go with 2 workers; this one runs on 1, is interrupted in its 4th
    # simulation run, and resumes: only the runs not finished are simulated again, to the same bytes.
    from pipeline.synth import generate as run_module

    again, real, calls = tmp_path / "again", run_module.simulate, []

    def interrupted(*args, **kwargs):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(run_module, "simulate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        synth(_small_cfg(again), workers=1)
    assert len(list((again / ".runs").glob("train-*.json"))) == 3 and not (again / "train.tfrecord").exists()
    calls.clear()
    monkeypatch.setattr(run_module, "simulate", lambda *a, **k: calls.append(1) or real(*a, **k))
    summary = synth(_small_cfg(again), workers=1)
    assert len(calls) == sum(s["runs"] for s in summary["splits"].values()) - 3
    for split in ("train", "val"):
        assert (again / f"{split}.tfrecord").read_bytes() == (synth_dir / f"{split}.tfrecord").read_bytes()
    assert not (again / ".runs").exists()


def test_the_scratch_of_another_config_starts_afresh_and_a_short_run_file_is_simulated_again(tmp_path):
    from pipeline.synth.generate import RunJob, WindowConfig, _job_record, _open_scratch, finished_run

    scratch = tmp_path / ".runs"
    _open_scratch(scratch, "key-a")
    job = RunJob("train", 2, "grid", 7, WindowConfig(), 3.0, scratch)
    records = scratch / "train-0002.tfrecord"
    records.write_bytes(b"x" * 30)
    output = {"split": "train", "run": 2, "family": "grid", "net_seed": 7, "params": {}, "record_bytes": [10, 20],
              "labels": [{}, {}], "dropped_overlap": 0, "dropped_offroad": 1, "windows_without_sdc": 0}  # fmt: skip
    (scratch / "train-0002.json").write_text(json.dumps({"job": _job_record(job), "output": output}))
    done = finished_run(job)
    assert done is not None and done.records_path == records and done.dropped_offroad == 1
    assert finished_run(RunJob("train", 2, "grid", 8, WindowConfig(), 3.0, scratch)) is None  # another network
    records.write_bytes(b"x" * 29)  # cut short: the record says 30 bytes
    assert finished_run(job) is None
    _open_scratch(scratch, "key-a")
    assert records.exists()  # the same fingerprint keeps what was finished
    _open_scratch(scratch, "key-b")
    assert not records.exists() and (scratch / "fingerprint").read_text() == "key-b"


def test_splits_use_different_networks(synth_dir):
    summary = json.loads((synth_dir / "summary.json").read_text())
    nets = {split: {(n["family"], n["net_seed"]) for n in s["networks"]} for split, s in summary["splits"].items()}
    assert not nets["train"] & nets["val"]
    points = {}
    for split in ("train", "val"):
        points[split] = {
            np.round(decode_scenario(data, "x").rg_xyz[:, :2], 1).tobytes()
            for _, data in iter_records(synth_dir / f"{split}.tfrecord")
        }
    assert not points["train"] & points["val"]


def test_bad_options_are_one_line_errors(tmp_path):
    for args, needle in (
        (["synth", "--out", str(tmp_path / "a"), "--families", "grid,moon"], "unknown network family 'moon'"),
        (["synth", "--out", str(tmp_path / "b"), "--train", "0"], "must be positive"),
    ):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and needle in res.stderr and "\n" not in res.stderr.strip()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = runner.invoke(app, ["synth", "--out", str(blocker / "sub"), *SMALL])
    assert res.exit_code == 2 and f"{blocker} is a file, not a folder" in res.stderr  # cli.check_out
    assert not list(tmp_path.rglob("*.tfrecord"))


def test_missing_sumo_is_a_clear_error(monkeypatch, tmp_path):
    def gone(name: str) -> str:
        raise InputError(f"SUMO binary {name!r} not found: install eclipse-sumo")

    monkeypatch.setattr("pipeline.synth.generate.sumo_binary", gone)
    with pytest.raises(UserError, match="not found"):
        synth(replace(_small_cfg(tmp_path / "x")))
