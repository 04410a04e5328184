"""The reward-term registry (sim/reward_terms.py): a new term joins by one module.

The toy term here, `standstill` (−1 per step where the SDC stands while its log drives), is
registered in this module alone; `--reward.terms standstill=0.5` adds half of it to every step's
reward, on top of the form's, and PPO's configuration carries it (a config file's [reward.terms]
table too). A configuration that weighs an unregistered term is refused before a step is run."""

from __future__ import annotations

import pytest
import torch
from simkit import constant_speed_track, edge_line, make_scenario
from typer.testing import CliRunner

from cli import app
from pipeline.training.ppo_config import PPOConfig
from sim.config import SimConfig
from sim.env import Simulator
from sim.errors import UserError
from sim.reward import RewardConfig
from sim.reward_terms import REWARD_TERMS, StepFacts, reward_term


def standstill(r: RewardConfig, f: StepFacts) -> torch.Tensor:
    """(B,) −1 where the SDC is below 0.5 m/s while the valid log drives faster than 2 m/s."""
    return -((f.speed < 0.5) & (f.log_speed > 2.0) & f.log_ok).to(f.speed.dtype)


@pytest.fixture
def toy_term():
    reward_term("standstill")(standstill)
    yield
    del REWARD_TERMS["standstill"]


def _lane():
    """A straight road, the SDC logged at 10 m/s along y = 0."""
    edges = [edge_line(-20, 150, -5.0, True), edge_line(-20, 150, 5.0, False)]
    return make_scenario([constant_speed_track(0.0, 0.0, 0.0, 10.0)], [(4.5, 2.0)], edges=edges)


def test_a_registered_term_adds_its_weighted_value_to_every_step(toy_term):
    plain = Simulator(_lane(), SimConfig(reward=RewardConfig()))
    toy = Simulator(_lane(), SimConfig(reward=RewardConfig(terms={"standstill": 0.5})))
    state = plain.reset()
    for accel in [-6.0] * 16 + [-4.0, 0.0, 0.0]:  # braking to a stop while the log drives on at 10 m/s
        nxt, a = plain.step(state, torch.tensor([[accel, 0.0]]))
        _, b = toy.step(state, torch.tensor([[accel, 0.0]]))
        standing = float(nxt.vel[0, 0].norm()) < 0.5
        assert float(b.reward[0] - a.reward[0]) == pytest.approx(-0.5 if standing else 0.0, abs=1e-6)
        state = nxt
    assert standing  # the last steps stood still


def test_the_cli_and_config_files_weigh_registered_terms(toy_term, monkeypatch, tmp_path):
    from pipeline import train_ppo as stage

    seen = []
    monkeypatch.setattr(stage, "run", lambda cfg, control, bars=None: seen.append(cfg) or {})
    monkeypatch.setattr(stage, "report", lambda out, summary: "")
    runner = CliRunner()
    base = ["train", "ppo", "--init", "ck", "--device", "cpu"]
    assert runner.invoke(app, [*base, "--reward.terms", "standstill=0.5"]).exit_code == 0
    config = tmp_path / "c.toml"
    config.write_text("[reward.terms]\nstandstill = 2\n")
    assert runner.invoke(app, [*base, "--config", str(config)]).exit_code == 0
    assert [c.reward.terms for c in seen] == [(("standstill", 0.5),), (("standstill", 2.0),)]
    assert seen[0].to_dict()["reward"]["terms"] == {"standstill": 0.5}
    assert "terms" not in PPOConfig().to_dict()["reward"]  # no term: the fingerprints of before
    bad = runner.invoke(app, [*base, "--reward.terms", "standstill"])
    assert bad.exit_code == 2 and "name=weight" in bad.output


def test_an_unregistered_term_is_refused_before_a_step():
    with pytest.raises(UserError, match="unknown reward term 'standstill'"):
        Simulator(_lane(), SimConfig(reward=RewardConfig(terms={"standstill": 1.0})))
