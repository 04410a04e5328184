"""Issue 40's PPO levers: the anchor's KL at the start's spread, the anchor's annealing, a frozen
spread, the behaviour-cloning term on the K scenarios' logged states, and that runs made before
the levers keep their fingerprints."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from torch.distributions import Beta, kl_divergence
from typer.testing import CliRunner

from cli import app
from model.checkpoint import load_model
from model.network import EasyChauffeur, compact
from model.tokens import TokenLayout
from pipeline.tokens.shards import load_shards
from pipeline.train_ppo import adapt_anchor, bc_rows
from pipeline.training.il_config import ILConfig
from pipeline.training.ppo_config import PPOConfig
from pipeline.training.ppo_policy import ActorCritic, at_spread, param_groups
from pipeline.util.input_error import InputError
from sim.choices import Dynamics
from sim.reward import RewardConfig

runner = CliRunner()
RESULTS = Path(__file__).resolve().parents[1] / "results"


def _beta(m, kappa, o=1.0):
    m, kappa = torch.tensor(m, dtype=torch.float64), torch.tensor(kappa, dtype=torch.float64)
    return Beta(m * kappa + o, (1 - m) * kappa + o)


def test_at_spread_keeps_the_mean_parameter_and_takes_the_reference_spread():
    p, q = _beta([0.32, 0.7], [50.0, 8.0]), _beta([0.30, 0.7], [1000.0, 400.0])
    moved = at_spread(p, q, 1.0)
    ref = _beta([0.32, 0.7], [1000.0, 400.0])  # by hand: p's m, q's κ
    assert torch.allclose(moved.concentration1, ref.concentration1) and torch.allclose(
        moved.concentration0, ref.concentration0
    )
    kl = kl_divergence(moved, q)
    assert kl[0] > 0 and abs(float(kl[1])) < 1e-9  # the second dimension differs in its spread only
    assert float(kl_divergence(p, q)[1]) > 1.0  # where the full KL is large


def test_the_mean_anchor_passes_no_gradient_to_the_spread(il_checkpoint):
    il, layout, _ = load_model(il_checkpoint)
    model = EasyChauffeur("tiny", "bicycle", 0.0, 1.0, "policy", "il-mean")
    model.load_state_dict(il.state_dict())
    model.init_spread((0.5, 0.005))
    anchor = EasyChauffeur("tiny", "bicycle", 0.0, 1.0, "policy", "il-mean")
    anchor.load_state_dict(model.state_dict())
    with torch.no_grad():  # the policy's spread moves away from the start's; its mean stays
        model.policy_head[-1].bias.add_(0.7)
    values = torch.zeros(4, layout.num_tokens, 7)
    mask = torch.zeros(4, layout.num_tokens, dtype=torch.bool)
    values[:, 0, 0], mask[:, 0] = 1.0, True  # one route token each
    values[:, 0, 1:] = torch.randn(4, 6)
    kls = {}
    for kind in ("full", "mean"):
        net = ActorCritic(model, layout, "small", 1, anchor, kind)
        model.zero_grad()
        kl = net(values, mask, torch.full((4, 2), 0.5), with_kl=True)[4]
        kl.sum().backward()
        kls[kind] = (kl.detach().sum().item(), model.policy_head[-1].bias.grad.abs().sum().item())
    assert kls["full"][0] > 1e-3 and kls["full"][1] > 0  # the spread's change costs KL
    assert kls["mean"][0] < 1e-6 and kls["mean"][1] < 1e-9  # the same mean: no KL, no pull on the spread


def test_the_kl_target_doubles_or_halves_the_anchor_weight():
    assert [adapt_anchor(1.0, kl, 0.01) for kl in (0.016, 0.015, 0.01, 0.0067, 0.006)] == [2.0, 1.0, 1.0, 1.0, 0.5]
    with pytest.raises(InputError, match="--anchor-target"):
        PPOConfig(anchor_target=0.01, anchor_anneal_steps=10)
    with pytest.raises(InputError, match="--anchor-target"):
        PPOConfig(anchor_target=0.01, anchor_coef=0.0)


def test_the_anchor_anneals_linearly_to_zero():
    cfg = PPOConfig(anchor_coef=2.0, anchor_anneal_steps=1000)
    assert [cfg.anchor_weight(s) for s in (0, 250, 1000, 5000)] == [2.0, 1.5, 0.0, 0.0]
    assert PPOConfig(anchor_coef=2.0).anchor_weight(10**9) == 2.0


def test_a_frozen_spread_does_not_move():
    model = EasyChauffeur("tiny", "bicycle", 0.0, 1.0, "policy", "il-mean")
    layout = TokenLayout.for_dynamics("bicycle")
    groups = param_groups(ActorCritic(model, layout), PPOConfig(spread_lr=0.0))
    assert groups[-1]["lr"] == 0.0 and groups[-1]["params"][0] is next(model.policy_head.parameters())
    assert param_groups(ActorCritic(model, layout), PPOConfig(spread_lr=None))[-1]["lr"] == PPOConfig().lr
    with pytest.raises(InputError, match="--spread-lr"):
        PPOConfig(spread_lr=-1.0)


def test_runs_made_before_the_levers_keep_their_configuration_and_fingerprint():
    path = RESULTS / "anchor" / "recipe-s0" / "config.json"
    stored = json.loads(path.read_text())["config"]
    cfg = PPOConfig(**{**stored, "reward": RewardConfig(**stored["reward"]), "init_std": tuple(stored["init_std"])})
    assert json.loads(json.dumps(cfg.to_dict())) == stored
    d = PPOConfig(anchor_kl="mean", anchor_anneal_steps=10).to_dict()
    assert d["anchor_kl"] == "mean" and d["anchor_anneal_steps"] == 10
    with pytest.raises(InputError, match="--bc-tokens"):
        PPOConfig(bc_coef=0.5)


@pytest.fixture(scope="module")
def bc_tokens(procedural_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("bc") / "tokens"
    res = runner.invoke(app, ["tokenise", "--store", str(procedural_store), "--split", "train", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def test_the_bc_term_is_ils_weighted_l1_on_the_k_scenarios_rows(bc_tokens):
    shards = load_shards(bc_tokens)
    ids = sorted(set(shards.scenario_id))[:3]
    layout = shards.manifest["layout"]
    rows = bc_rows(bc_tokens, ids, layout, Dynamics.BICYCLE, seed=5, device="cpu")
    mine = [i for i, s in enumerate(shards.scenario_id) if s in ids]
    assert rows.rows == len(mine) and rows.scenarios == 3 and 0 < rows.rows < len(shards.scenario_id)
    torch.manual_seed(0)
    model = EasyChauffeur("tiny", "bicycle", 0.0, 1.0, "policy", "il-mean").eval()
    loss = rows.loss(model, iteration=3, step=1, batch_size=7)
    g = torch.Generator().manual_seed(5 * 1_000_003 + 3 * 1_009 + 1)
    idx = torch.randint(len(mine), (7,), generator=g)
    w = ILConfig(dynamics="bicycle").raw_loss_weights
    ref = 0.0
    for i in idx.tolist():  # a loop over the drawn rows
        v, m = compact(rows.values[i : i + 1], rows.mask[i : i + 1], layout)
        with torch.no_grad():
            pred = model(v, m)[0]
        ref += sum(w[d] * abs(float(pred[d]) - float(rows.action[i, d])) for d in range(2))
    assert loss.item() == pytest.approx(ref / 7, rel=1e-5)
    assert rows.loss(model, 3, 1, 7).item() == loss.item()  # the same draw for the same (iteration, step)
    with pytest.raises(InputError, match="no row"):
        bc_rows(bc_tokens, ["not-a-scenario"], layout, Dynamics.BICYCLE, 0, "cpu")
    with pytest.raises(InputError, match="token layout"):
        bc_rows(bc_tokens, ids, TokenLayout(max_route=3, max_road=4, max_agents=5), Dynamics.BICYCLE, 0, "cpu")


@pytest.mark.slow
def test_a_run_with_every_lever_logs_the_bc_loss_and_resumes_bit_for_bit(procedural_store, il_checkpoint, bc_tokens,
                                                                          tmp_path):  # fmt: skip
    def args(out, *extra):
        return ["train", "--policy", "ppo", "--store", str(procedural_store), "--init", str(il_checkpoint), "--out",
                str(out), "--num-envs", "6", "--rollout-steps", "8", "--minibatch-size", "16", "--total-steps", "192",
                "--val-every", "0", "--checkpoint-every", "1", "--value-warmup", "1", "--device", "cpu",
                "--anchor-kl", "mean", "--anchor-anneal-steps", "100", "--bc-coef", "0.5", "--bc-tokens",
                str(bc_tokens), "--spread-lr", "0", *extra]  # fmt: skip

    for extra in ((), ("--stop-after-iterations", "2")):
        res = runner.invoke(app, args(tmp_path / ("straight" if not extra else "split"), *extra))
        assert res.exit_code == 0, res.output
    res = runner.invoke(app, args(tmp_path / "split", "--resume"))
    assert res.exit_code == 0, res.output
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("straight", "split"))
    assert a["weights_sha256"] == b["weights_sha256"]
    rows = list(csv.DictReader((tmp_path / "straight" / "iterations.csv").open()))
    assert all(float(r["bc_loss"]) > 0 for r in rows[1:])  # after the value warm-up
    config = json.loads((tmp_path / "straight" / "config.json").read_text())["config"]
    assert config["bc_tokens"] == str(bc_tokens) and config["anchor_kl"] == "mean"
    il, _, _ = load_model(il_checkpoint)
    trained, _, _ = load_model(tmp_path / "straight" / "checkpoint")
    spread = [k for k in il.state_dict() if k.startswith("policy_head")]
    # spread-lr 0: the policy head stays where init_spread set it (its bias is the IL checkpoint's no longer)
    start = EasyChauffeur("tiny", "bicycle", 0.0, 1.0, "policy", "il-mean")
    start.load_state_dict(il.state_dict())
    start.init_spread(PPOConfig().init_std)
    assert all(torch.equal(trained.state_dict()[k], start.state_dict()[k]) for k in spread)


@pytest.mark.slow
def test_the_adapted_anchor_weight_is_logged_and_resumed(procedural_store, il_checkpoint, tmp_path):
    def args(out, *extra):
        return ["train", "--policy", "ppo", "--store", str(procedural_store), "--init", str(il_checkpoint), "--out",
                str(out), "--num-envs", "6", "--rollout-steps", "8", "--minibatch-size", "16", "--total-steps", "240",
                "--val-every", "0", "--checkpoint-every", "1", "--value-warmup", "1", "--device", "cpu",
                "--anchor-target", "1e-9", *extra]  # fmt: skip

    for out, extra in (("straight", ()), ("split", ("--stop-after-iterations", "3"))):
        res = runner.invoke(app, args(tmp_path / out, *extra))
        assert res.exit_code == 0, res.output
    res = runner.invoke(app, args(tmp_path / "split", "--resume"))
    assert res.exit_code == 0, res.output
    rows = [list(csv.DictReader((tmp_path / d / "iterations.csv").open())) for d in ("straight", "split")]
    coefs = [float(r["anchor_coef"]) for r in rows[0]]
    # a target no KL stays under: the weight doubles after every policy iteration (the first is the value's)
    assert coefs == [1.0, 1.0, 2.0, 4.0, 8.0]
    assert coefs == [float(r["anchor_coef"]) for r in rows[1]]
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("straight", "split"))
    assert a["weights_sha256"] == b["weights_sha256"]
