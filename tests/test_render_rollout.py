"""Rendered rollouts and the simulator CLI commands (`ecd rollout`, `ecd bench sim`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image
from simkit import FixedActionPlanner
from typer.testing import CliRunner

from cli import app
from pipeline.store.loader import ScenarioStore
from pipeline.viz.rollout_frames import render_rollout, simulated_scenario
from sim.closed_loop import rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.errors import UserError
from sim.planners import ConstantVelocityPlanner

runner = CliRunner()


@pytest.fixture(scope="module")
def cv_rollout(synth_store):
    store = ScenarioStore(synth_store)
    sc = store.load("train", store.ids("train")[:2])
    return sc, rollout(Simulator(sc, SimConfig()), ConstantVelocityPlanner(), record=True)


def test_simulated_scenario_holds_the_simulated_poses(cv_rollout):
    sc, r = cv_rollout
    sim_sc = simulated_scenario(sc, r, 1)
    tr = r.trace
    for k in (0, 5, int(r.final.steps[1])):
        t = int(tr.t[1, k])
        assert torch.equal(sim_sc.log.xyz[0, :, t], tr.xyz[1, :, k])
        assert torch.equal(sim_sc.log.valid[0, :, t], tr.valid[1, :, k])
    assert torch.equal(sim_sc.log.xyz[0, :, :10], sc.log.xyz[1, :, :10])  # history stays the log's


def test_gif_and_png_outputs(cv_rollout, tmp_path):
    sc, r = cv_rollout
    gif = render_rollout(sc, r, 0, tmp_path / "a.gif", title="cv", every=10, dpi=40)
    with Image.open(gif) as im:
        assert im.n_frames == len(range(0, int(r.final.steps[0]) + 1, 10)) + (int(r.final.steps[0]) % 10 != 0)
    png = render_rollout(sc, r, 0, tmp_path / "a.png", title="cv", dpi=40)
    img = np.asarray(Image.open(png))
    assert img.shape[0] < img.shape[1] * 1.2 and img.std() > 10  # a 2 x 2 grid with content
    with pytest.raises(UserError, match=r"\.gif or \.png"):
        render_rollout(sc, r, 0, tmp_path / "a.mp4", title="cv")
    assert not (tmp_path / "a.mp4").exists()


def test_flagged_steps_outline_the_sdc_in_violet(synth_store, tmp_path):
    store = ScenarioStore(synth_store)
    sc = store.load("train", store.ids("train"))
    r = rollout(Simulator(sc, SimConfig()), FixedActionPlanner((1.0, 0.08)), record=True)
    b = int(r.steps["offroad"].any(1).nonzero()[0])
    path = render_rollout(sc, r, b, tmp_path / "f.png", title="turning", dpi=50)
    img = np.asarray(Image.open(path).convert("RGB")).astype(int)
    violet = (abs(img[..., 0] - 0x94) < 30) & (img[..., 1] < 40) & (abs(img[..., 2] - 0xD3) < 30)
    assert violet.sum() > 20


def test_rollout_command(synth_store, tmp_path):
    out = tmp_path / "r.png"
    res = runner.invoke(
        app, ["rollout", str(synth_store), "--split", "val", "--planner", "constant-velocity", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert out.is_file() and "collision=" in res.output
    for args, msg in (
        (["--planner", "magic"], "unknown planner"),
        (["--dynamics", "tank"], "Invalid value for '--dynamics'"),
        (["--agents", "ghosts"], "Invalid value for '--agents'"),
        (["--planner", str(tmp_path)], "not a checkpoint"),
    ):
        res = runner.invoke(app, ["rollout", str(synth_store), "--out", str(tmp_path / "x.gif"), *args])
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output, res.output


def test_bench_sim_prints_the_table(synth_store):
    res = runner.invoke(app, ["bench", "sim", "--store", str(synth_store), "--batch", "3", "--agents", "reactive"])
    assert res.exit_code == 0, res.output
    row = [line for line in res.output.splitlines() if line.startswith("| reactive")]
    assert len(row) == 1 and float(row[0].split("|")[5].replace(",", "")) > 0
    for args, msg in ((["--batch", "0"], "--batch"), (["--agents", "idm"], "--agents"), (["--batch", "x"], "--batch")):
        res = runner.invoke(app, ["bench", "sim", "--store", str(synth_store), *args])
        assert res.exit_code == 2 and msg in res.output, res.output
