"""Sampled evaluation (`ecd eval --sample`): a checkpoint acting with draws of its Beta policy, from
a seeded stream of its own; an IL checkpoint sampled as PPO's il-mean start (`--sample-std`)."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from cli import app
from model.checkpoint import load_model
from model.planner import LearnedPlanner
from pipeline.store.loader import ScenarioStore
from pipeline.training.ppo_config import PPOConfig
from pipeline.training.ppo_policy import load_init
from sim.config import SimConfig
from sim.env import Simulator

runner = CliRunner()


def _state(store):
    batch = next(ScenarioStore(store).batches("val", 6))
    sim = Simulator(batch, SimConfig())
    return sim, sim.reset()


def test_a_sampled_il_checkpoint_is_ppos_il_mean_start(procedural_store, il_checkpoint):
    sim, state = _state(procedural_store)
    std = PPOConfig().init_std
    sampled = LearnedPlanner.load(il_checkpoint, sample_seed=5, init_std=std)
    assert sampled.name.startswith("il-bicycle-sampled(0.5,0.005):") and sampled.sample_std == std
    ppo, _, _ = load_init(PPOConfig(), il_checkpoint, "cpu")  # what PPO's rollouts sample at iteration 0
    latent = sampled.model.encoder(*_tokens(sampled, sim, state))
    want, got = ppo.policy(ppo.encoder(*_tokens(sampled, sim, state))), sampled.model.policy(latent)
    torch.testing.assert_close(got.concentration1, want.concentration1, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(got.concentration0, want.concentration0, rtol=1e-3, atol=1e-3)
    # The Beta is Beta(mκ + 1, (1 − m)κ + 1) with m the IL action on [0, 1]; draws spread around it.
    m = sampled.model.to_unit(LearnedPlanner.load(il_checkpoint).act(sim, state))
    kappa = got.concentration1 + got.concentration0 - 2
    torch.testing.assert_close(got.concentration1, m * kappa + 1, rtol=1e-4, atol=1e-4)
    draws = torch.stack([sampled.act(sim, state) for _ in range(400)])  # (400, B, 2)
    spread = draws.std(0).mean(0)  # per dimension, action units
    assert 0.8 * std[0] < float(spread[0]) < 1.25 * std[0] and 0.8 * std[1] < float(spread[1]) < 1.25 * std[1]


def _tokens(planner, sim, state):
    from model.network import compact
    from model.tokens import observe

    tok = observe(sim, state, planner.layout)
    return compact(tok.values, tok.mask, planner.layout)


def test_sampling_is_seeded_its_own_stream_and_leaves_the_global_one_alone(procedural_store, il_checkpoint):
    sim, state = _state(procedural_store)
    std = (0.5, 0.005)
    first, again = (LearnedPlanner.load(il_checkpoint, sample_seed=1, init_std=std) for _ in range(2))
    other = LearnedPlanner.load(il_checkpoint, sample_seed=2, init_std=std)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a1, a2 = first.act(sim, state), first.act(sim, state)
    assert torch.equal(torch.get_rng_state(), before)  # the global stream untouched
    assert torch.equal(again.act(sim, state), a1) and torch.equal(again.act(sim, state), a2)  # the same stream
    assert not torch.equal(a1, a2)  # a stream, not one draw repeated
    assert not torch.equal(other.act(sim, state), a1)
    mean = LearnedPlanner.load(il_checkpoint).act(sim, state)
    assert not torch.allclose(a1, mean)
    model, _, _ = load_model(il_checkpoint)
    assert (a1.abs() <= torch.tensor(model.dynamics.action_high)).all()  # inside the bounds


@pytest.mark.slow  # seconds: left out of the quick tier
def test_eval_sample_records_the_draw_and_refuses_what_has_no_distribution(procedural_store, il_checkpoint, tmp_path):
    base = ["eval", "--store", str(procedural_store), "--planners", str(il_checkpoint), "--device", "cpu",
            "--limit", "4"]  # fmt: skip
    res = runner.invoke(app, [*base, "--sample", "--sample-std", "0.5,0.005", "--seed", "3", "--out",
                              str(tmp_path / "s")])  # fmt: skip
    assert res.exit_code == 0, res.output
    config = json.loads((tmp_path / "s" / "config.json").read_text())
    assert config["planners"][0]["sample_seed"] == 3 and config["planners"][0]["sample_std"] == [0.5, 0.005]
    planners = set(pq.read_table(tmp_path / "s" / "episodes.parquet").column("planner").to_pylist())
    assert planners == {f"il-bicycle-sampled(0.5,0.005):{il_checkpoint.parent.name}"}
    again = runner.invoke(app, [*base, "--sample", "--sample-std", "0.5,0.005", "--seed", "3", "--out",
                                str(tmp_path / "s2")])  # fmt: skip
    assert again.exit_code == 0
    cols = ["scenario_id", "arrived", "offroad", "collision", "progress"]
    t1, t2 = (pq.read_table(tmp_path / d / "episodes.parquet").select(cols) for d in ("s", "s2"))
    assert t1.equals(t2)  # the same seed, the same episodes
    res = runner.invoke(app, ["render", "episodes", str(tmp_path / "s"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "cannot be re-simulated" in res.output  # not the mean policy's episodes instead
    for args, needle in (
        (["--sample"], "an IL checkpoint has no distribution"),
        (["--sample-std", "0.5,0.005"], "it needs --sample"),
        (["--sample", "--sample-std", "0.5"], "--sample-std needs 2 positive numbers"),
    ):
        res = runner.invoke(app, [*base, *args, "--out", str(tmp_path / "bad")])
        assert res.exit_code == 2 and needle in res.output and len(res.output.strip().splitlines()) == 1, res.output
    res = runner.invoke(app, ["eval", "--store", str(procedural_store), "--planners", "expert", "--sample", "--out",
                              str(tmp_path / "bad")])  # fmt: skip
    assert res.exit_code == 2 and "expert is deterministic" in res.output


def test_checkpoint_names_keep_two_runs_best_checkpoints_apart(tmp_path):
    from model.planner import checkpoint_planner_name

    config = {"policy": "ppo", "dynamics": "bicycle"}
    names = [
        checkpoint_planner_name(tmp_path / run / sub, config) for run in ("s0", "s1") for sub in ("checkpoint", "best")
    ]
    assert names == ["ppo-bicycle:s0", "ppo-bicycle:s0/best", "ppo-bicycle:s1", "ppo-bicycle:s1/best"]
    assert checkpoint_planner_name(tmp_path / "exported", {"dynamics": "delta"}) == "il-delta:exported"
