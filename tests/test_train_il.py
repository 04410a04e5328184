"""IL training: loss, compaction, checkpoints, learning, resume, DDP with 2 gloo processes, bad input."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from model.checkpoint import load_model, save_checkpoint
from model.network import EasyChauffeur, compact
from model.planner import LearnedPlanner
from model.tokens import TokenLayout
from pipeline.tokens.shards import load_shards
from pipeline.train_il import lr_at
from pipeline.training.il_config import ILConfig
from pipeline.training.il_loss import weighted_l1
from sim.errors import UserError

runner = CliRunner()
TINY = ["--preset", "tiny", "--batch-size", "64", "--lr", "1e-3", "--device", "cpu", "--val-limit", "2"]


def _tokens(store, tmp_path_factory, dynamics):
    out = tmp_path_factory.mktemp("tok") / dynamics
    res = runner.invoke(app, ["tokenise", "--store", str(store), "--dynamics", dynamics, "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def tokens(synth_store, tmp_path_factory):
    return _tokens(synth_store, tmp_path_factory, "bicycle")


@pytest.fixture(scope="module")
def waypoint_tokens(synth_store, tmp_path_factory):
    return _tokens(synth_store, tmp_path_factory, "delta")


def test_weighted_l1_by_hand():
    pred = torch.tensor([[1.0, 0.1], [0.0, -0.2]])
    target = torch.tensor([[0.5, 0.0], [1.0, 0.0]])
    loss, per_dim = weighted_l1(pred, target, torch.tensor([1.0, 5.0]))
    assert float(loss) == pytest.approx(((0.5 + 5 * 0.1) + (1.0 + 5 * 0.2)) / 2)
    assert per_dim.tolist() == pytest.approx([0.75, 0.15])


def test_loss_weights_in_normalized_and_raw_units():
    # normalised actions: error / half range; bicycle ranges a in [-6, 6], kappa in [-0.3, 0.3]
    assert ILConfig(dynamics="bicycle").raw_loss_weights == pytest.approx((1 / 6, 5 / 0.3))
    assert ILConfig(dynamics="delta").raw_loss_weights == pytest.approx((1 / 6, 50 / 6, 50 / math.pi))
    assert ILConfig(dynamics="bicycle", loss_units="raw").raw_loss_weights == (1.0, 5.0)
    assert ILConfig(dynamics="bicycle", weights=(2.0, 3.0), loss_units="raw").raw_loss_weights == (2.0, 3.0)
    with pytest.raises(UserError, match="loss-units"):
        ILConfig(loss_units="percent")


def test_learning_rate_schedules_by_hand():
    const = ILConfig(lr=1e-3)
    assert [lr_at(const, s, 5) for s in range(5)] == [1e-3] * 5  # the paper: no decay
    cos = ILConfig(lr=1e-3, lr_schedule="cosine")
    # cos schedule over 5 steps: 0.5 (1 + cos(pi s / 4)) at s = 0, 2, 4
    assert [lr_at(cos, s, 5) for s in (0, 2, 4)] == pytest.approx([1e-3, 0.5e-3, 0.0])
    warm = ILConfig(lr=1e-3, warmup_steps=4)
    assert [lr_at(warm, s, 10) for s in range(5)] == pytest.approx([0.25e-3, 0.5e-3, 0.75e-3, 1e-3, 1e-3])
    with pytest.raises(UserError, match="lr-schedule"):
        ILConfig(lr_schedule="step")


def test_compaction_does_not_change_the_output(tokens):
    data = load_shards(tokens)
    layout = data.manifest["layout"]
    model = EasyChauffeur("tiny", "bicycle").eval()
    v, m = data.tokens[:64], data.mask[:64]
    cv, cm = compact(v, m, layout)
    assert cv.shape[1] < v.shape[1] / 2
    with torch.no_grad():
        assert torch.allclose(model(v, m), model(cv, cm), atol=1e-5)


def test_checkpoint_round_trip_and_corruption(tmp_path):
    model = EasyChauffeur("tiny", "delta").eval()
    layout = TokenLayout.for_dynamics("delta")
    path = save_checkpoint(tmp_path / "ckpt", model, layout, {"policy": "il"})
    loaded, lay, cfg = load_model(path)
    assert lay == layout and cfg["dynamics"] == "delta"
    g = torch.Generator().manual_seed(5)
    x = torch.randn(3, layout.num_tokens, 7, generator=g)
    x[..., 0] = torch.randint(0, 3, (3, layout.num_tokens), generator=g).float()
    m = torch.rand(3, layout.num_tokens, generator=g) > 0.3
    with torch.no_grad():
        assert torch.equal(model(x, m), loaded(x, m))
    with pytest.raises(UserError, match="leave --dynamics out"):
        LearnedPlanner.load(path, "bicycle")
    (path / "model.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(UserError, match="corrupt or incompatible"):
        load_model(path)
    (path / "config.json").write_text("{")
    with pytest.raises(UserError, match="corrupt checkpoint config"):
        load_model(path)


def test_training_learns_and_writes_a_run(synth_store, waypoint_tokens, tmp_path):
    run = tmp_path / "run"
    res = runner.invoke(app, ["train", "--store", str(synth_store), "--tokens", str(waypoint_tokens), "--out", str(run),
                              "--dynamics", "delta", "--epochs", "12", *TINY, "--val-every", "6"])  # fmt: skip
    assert res.exit_code == 0, res.output
    for name in (
        "config.json",
        "losses.csv",
        "validation.csv",
        "curves.png",
        "summary.json",
        "checkpoint/model.pt",
        "best/model.pt",
    ):
        assert (run / name).is_file(), name
    losses = [float(line.split(",")[3]) for line in (run / "losses.csv").read_text().splitlines()[1:]]
    assert len(losses) == 12 * 7  # 400 samples, batch 64: 7 steps per epoch
    # It learns: the last epoch beats the best constant prediction (per-dimension median, for L1).
    y = load_shards(waypoint_tokens).action
    constant = float((torch.tensor([1.0, 50.0, 50.0]) * (y - y.median(0).values).abs().mean(0)).sum())
    print("loss first/last epoch, best constant:", sum(losses[:7]) / 7, sum(losses[-7:]) / 7, constant)
    assert sum(losses[-7:]) / 7 < 0.5 * constant
    assert len((run / "validation.csv").read_text().splitlines()) == 3  # header + epochs 6 and 12
    ckpt = str(run / "checkpoint")
    res = runner.invoke(app, ["eval", "--store", str(synth_store), "--split", "val", "--planners", ckpt,
                              "--out", str(tmp_path / "ev"), "--device", "cpu"])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert "| il-delta:run | delta |" in res.output, res.output


def _weights(path):
    model, _, _ = load_model(path)
    return model.state_dict()


def test_interrupted_and_resumed_run_equals_an_uninterrupted_one(synth_store, tokens, tmp_path):
    # Dropout on (0.1), validation between epochs: the resumed run must continue every RNG stream.
    base = ["train", "--store", str(synth_store), "--tokens", str(tokens), *TINY, "--epochs", "2", "--dropout", "0.1"]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert runner.invoke(app, [*base, "--out", str(whole)]).exit_code == 0
    res = runner.invoke(app, [*base, "--out", str(parts), "--stop-after-steps", "7"])  # 7 steps = epoch 1 of 2
    assert res.exit_code == 0, res.output
    trainer = torch.load(parts / "checkpoint" / "trainer.pt", weights_only=True)
    assert trainer["epoch"] == 1 and trainer["step"] == 7
    assert any(not torch.equal(a, b) for a, b in zip(_weights(parts / "checkpoint").values(),
                                                     _weights(whole / "checkpoint").values(), strict=True))  # fmt: skip
    res = runner.invoke(app, [*base, "--out", str(parts)])
    assert res.exit_code == 2 and "--resume" in res.output
    res = runner.invoke(app, [*base, "--out", str(parts), "--resume", "--lr", "0.1"])
    assert res.exit_code == 2 and "different arguments" in res.output
    res = runner.invoke(app, [*base, "--out", str(parts), "--resume"])
    assert res.exit_code == 0, res.output
    a, b = _weights(whole / "checkpoint"), _weights(parts / "checkpoint")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert json.loads((parts / "summary.json").read_text())["steps"] == 14


def test_a_run_stopped_mid_epoch_resumes_at_its_step(synth_store, tokens, tmp_path):
    base = ["train", "--store", str(synth_store), "--tokens", str(tokens), *TINY, "--epochs", "1", "--dropout", "0.1",
            "--val-every", "0"]  # fmt: skip
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert runner.invoke(app, [*base, "--out", str(whole)]).exit_code == 0
    assert runner.invoke(app, [*base, "--out", str(parts), "--stop-after-steps", "3"]).exit_code == 0
    trainer = torch.load(parts / "checkpoint" / "trainer.pt", weights_only=True)
    assert (trainer["epoch"], trainer["epoch_step"], trainer["step"]) == (0, 3, 3)
    assert runner.invoke(app, [*base, "--out", str(parts), "--resume"]).exit_code == 0
    a, b = _weights(whole / "checkpoint"), _weights(parts / "checkpoint")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert len((parts / "losses.csv").read_text().splitlines()) == 1 + 7


def test_bad_input(synth_store, tokens, tmp_path):
    for args, msg in (
        (["--dynamics", "delta", "--tokens", str(tokens)], "carry bicycle actions"),
        (["--no-ego-token"], "delta only"),
        (["--policy", "ppo"], "No such option: --batch-size"),  # the alias of `ecd train ppo`: IL's options refused
        (["--dynamics", "waypoints"], "Invalid value"),
        (["--preset", "huge"], "Invalid value for '--preset'"),
        (["--weights", "1,2,3"], "needs 2 numbers"),
        (["--tokens", str(tmp_path / "none"), "--subset", str(tmp_path / "missing.json")], "not found"),
    ):
        res = runner.invoke(app, ["train", "--store", str(synth_store), "--out", str(tmp_path / "r"), *TINY, *args])
        assert res.exit_code == 2 and msg in res.output and "Traceback" not in res.output, (args, res.output)
    assert ILConfig().loss_weights == (1.0, 5.0) and ILConfig(dynamics="delta").loss_weights == (1.0, 50.0, 50.0)


@pytest.mark.slow
def test_two_gloo_processes_end_with_identical_weights(synth_store, tokens, tmp_path):
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "cli",
           "train", "--store", str(synth_store), "--tokens", str(tokens), "--out", str(run), "--epochs", "2",
           *TINY, "--val-every", "0"]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    digests = [json.loads((run / "ranks" / f"rank-{r}.json").read_text()) for r in (0, 1)]
    assert digests[0]["world"] == 2 and digests[0]["sha256"] == digests[1]["sha256"]
    # Training happened: 400 samples, 2 ranks x 64 per step -> 4 steps per epoch.
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 8 and summary["samples"] == 8 * 128 - 2 * (4 * 128 - 400)
    torch.manual_seed(0)  # the run's own initialisation (seed 0), so only training can tell them apart
    init = EasyChauffeur("tiny", "bicycle").state_dict()
    trained = _weights(run / "checkpoint")
    assert not torch.equal(init["encoder.query"], trained["encoder.query"])
    assert torch.equal(init["value_head.0.weight"], trained["value_head.0.weight"])  # frozen PPO head: same init
