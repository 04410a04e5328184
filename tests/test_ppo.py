"""PPO: GAE against a loop reference, episode ends and the truncation bootstrap, per-slot restarts,
the Beta policy, head distillation, the run end to end (checkpoint into the evaluator), bit-for-bit
resume, DDP with 2 gloo processes, and the one-line errors."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from types import SimpleNamespace

import pytest
import torch
from typer.testing import CliRunner

from cli import app
from model.checkpoint import load_model, save_checkpoint
from model.network import BETA_PARAMS, EasyChauffeur, compact
from model.tokens import TokenLayout, observe
from pipeline.store.loader import ScenarioStore
from pipeline.training.ppo_config import PPOConfig
from pipeline.training.ppo_envs import ScenarioStream, TrainingEnvs, terminal_end
from pipeline.training.ppo_loss import gae
from pipeline.training.ppo_policy import distill_heads, load_init
from sim.bank import ScenarioBank
from sim.batching import select
from sim.env import Simulator
from sim.reward import RewardConfig

runner = CliRunner()
TIMING = ("sps_rollout", "sps_update", "sps")


def _ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res


def _ppo_args(store, init, out, *extra):
    return ["train", "--policy", "ppo", "--store", str(store), "--init", str(init), "--out", str(out),
            "--num-envs", "6", "--rollout-steps", "8", "--minibatch-size", "16", "--total-steps", "192",
            "--val-limit", "2", "--val-every", "2", "--checkpoint-every", "1", "--value-warmup", "1", "--device", "cpu",
            *extra]  # fmt: skip


# --------------------------------------------------------------------------- returns


def test_gae_matches_a_loop_over_slots_and_steps():
    g = torch.Generator().manual_seed(0)
    t, n, gamma, lam = 7, 5, 0.9, 0.8
    rewards, values = torch.randn(t, n, generator=g), torch.randn(t, n, generator=g)
    dones = (torch.rand(t, n, generator=g) < 0.3).float()
    next_value = torch.randn(n, generator=g)
    adv, ret = gae(rewards, values, dones, next_value, gamma, lam)
    for j in range(n):  # the textbook recursion, one slot at a time
        a = 0.0
        for k in reversed(range(t)):
            nv = float(next_value[j]) if k == t - 1 else float(values[k + 1, j])
            live = 1.0 - float(dones[k, j])
            delta = float(rewards[k, j]) + gamma * nv * live - float(values[k, j])
            a = delta + gamma * lam * live * a
            assert adv[k, j].item() == pytest.approx(a, abs=1e-5)
            assert ret[k, j].item() == pytest.approx(a + float(values[k, j]), abs=1e-5)


def test_only_ending_collisions_and_offroad_are_terminal():
    state = SimpleNamespace(collision=torch.tensor([True, False, False, True]),
                            offroad=torch.tensor([False, True, False, True]))  # fmt: skip
    both = PPOConfig()
    assert terminal_end(state, both).tolist() == [True, True, False, True]
    none = PPOConfig(end_on_collision=False, end_on_offroad=False)
    assert terminal_end(state, none).tolist() == [False, False, False, False]
    only = PPOConfig(end_on_collision=False)
    assert terminal_end(state, only).tolist() == [False, True, False, True]


def test_the_reward_form_sets_whether_failures_end_episodes():
    """bounded: a collision or offroad ends the episode (unless told otherwise); authors: full
    length, as the released config runs them; an explicit choice wins either way."""
    assert PPOConfig().end_on_collision and PPOConfig().end_on_offroad
    authors = RewardConfig(form="authors")
    cfg = PPOConfig(reward=authors)
    assert not cfg.end_on_collision and not cfg.end_on_offroad
    assert not cfg.sim_config().end_on_collision and cfg.sim_config().reward.form == "authors"
    assert PPOConfig(reward=authors, end_on_offroad=True).end_on_offroad
    assert cfg.to_dict()["end_on_collision"] is False  # resolved before it is fingerprinted


def test_the_anchor_defaults_to_one_where_the_start_is_the_il_policy():
    """The pull towards the start is on by default (issue 28's E4) only where the start is the IL
    policy: il-mean, or heads distilled from the IL head; fresh alpha-beta heads start untrained."""
    assert PPOConfig().anchor_coef == 1.0 and PPOConfig().to_dict()["anchor_coef"] == 1.0
    assert PPOConfig(init_heads="distill", beta_param="mean-concentration").anchor_coef == 1.0
    assert PPOConfig(beta_param="alpha-beta").anchor_coef == 0.0
    assert PPOConfig(beta_param="alpha-beta", anchor_coef=0.5).anchor_coef == 0.5
    assert PPOConfig(anchor_coef=0.0).anchor_coef == 0.0
    assert PPOConfig(anchor_coef=1.0).to_dict() == PPOConfig().to_dict()  # explicit or default: one fingerprint


def test_the_cli_builds_the_reward_form_its_episode_ends_and_the_clipping(monkeypatch, tmp_path):
    from pipeline import train_ppo as stage

    seen = []
    monkeypatch.setattr(stage, "run", lambda cfg, control, bars=None: seen.append(cfg) or {})
    monkeypatch.setattr(stage, "report", lambda out, summary: "")
    base = ["train", "ppo", "--init", str(tmp_path), "--out", str(tmp_path / "run"), "--device", "cpu"]
    _ok([*base, "--reward.form", "authors"])
    _ok([*base, "--reward.form", "authors", "--end-on-collision"])
    _ok(base)
    _ok([*base, "--grad-clip", "separate", "--val-split", "train", "--val-subset", str(tmp_path / "held.json")])
    _ok([*base, "--reward.form", "carl", "--reward.wrongway-factor", "0.25"])
    _ok([*base, "--beta-param", "alpha-beta"])
    _ok([*base, "--beta-param", "alpha-beta", "--anchor-coef", "0.5"])
    authors, authors_ends, bounded, separate, carl, fresh, fresh_anchored = seen
    assert bounded.anchor_coef == 1.0 and fresh.anchor_coef == 0.0 and fresh_anchored.anchor_coef == 0.5
    assert carl.reward.form == "carl" and carl.reward.wrongway_factor == 0.25 and carl.end_on_collision
    assert bounded.val_subset is None and separate.val_subset == str(tmp_path / "held.json")
    assert bounded.grad_clip == "joint" and separate.grad_clip == "separate"
    assert authors.reward.form == "authors" and not authors.end_on_collision and not authors.end_on_offroad
    assert authors_ends.end_on_collision and not authors_ends.end_on_offroad
    assert bounded.reward == RewardConfig() and bounded.end_on_collision and bounded.end_on_offroad


def test_validation_on_a_subset_manifest_runs_exactly_its_scenarios(procedural_store, il_checkpoint, tmp_path):
    from pipeline.episodes.episode_runner import validate
    from sim.choices import Agents, IdmMode, Protocol

    model, layout, _ = load_model(il_checkpoint)
    first = ScenarioStore(procedural_store).ids("train")[:3]
    held = tmp_path / "held.txt"
    held.write_text("\n".join(reversed(first)) + "\n")  # the first three, in another order
    args = (Agents.LOG, IdmMode.WAYMAX, Protocol.FULL_EPISODE, "cpu", "il")
    on_subset = validate(model, layout, procedural_store, "train", None, *args, subset=held)
    assert on_subset == validate(model, layout, procedural_store, "train", 3, *args)
    assert on_subset["episodes"] == 3
    assert validate(model, layout, procedural_store, "train", 2, *args, subset=held)["episodes"] == 2


def test_an_unknown_reward_form_is_one_line():
    res = runner.invoke(app, ["train", "ppo", "--reward.form", "carrot", "--init", "x"])
    assert res.exit_code == 2 and "carrot" in res.output


def test_scenario_stream_covers_every_scenario_per_pass_and_resumes():
    s = ScenarioStream(5, seed=1)
    first = torch.cat([s.next(3), s.next(4), s.next(3)])
    assert sorted(first[:5].tolist()) == [0, 1, 2, 3, 4] and sorted(first[5:].tolist()) == [0, 1, 2, 3, 4]
    saved = s.state_dict()
    a = s.next(7)
    s2 = ScenarioStream(5, seed=99)
    s2.load_state_dict(saved)
    assert torch.equal(s2.next(7), a)


# --------------------------------------------------------------------------- environment slots


def test_slots_restart_on_the_next_scenario_and_truncations_keep_their_final_state(procedural_store):
    reader = ScenarioStore(procedural_store)
    ids = reader.ids("train")
    sc = reader.load("train", ids)
    cfg = PPOConfig(num_envs=3, end_on_collision=False, end_on_offroad=False)
    layout = TokenLayout.for_dynamics("bicycle")
    env = TrainingEnvs(ScenarioBank(sc, cfg.sim_config()), 3, seed=0, cfg=cfg, layout=layout)
    first = env.slot_scenario.clone()
    ref = Simulator(select(sc, first), cfg.sim_config())  # the same three episodes without restarts
    r_state = ref.reset()
    zero = torch.zeros(3, 2)
    for step in range(80):
        out = env.step(zero)
        r_state, _ = ref.step(r_state, zero)
        if step < 79:
            assert not out.ended.any()
    # t = 90: every episode ends by the time limit, a truncation; the bootstrap sees the final state.
    assert out.ended.all() and out.truncated.all()
    values, mask = observe(ref, r_state, layout).values, observe(ref, r_state, layout).mask
    assert torch.equal(out.final_tokens[0], values) and torch.equal(out.final_tokens[1], mask)
    assert out.finished["steps"].tolist() == [80, 80, 80]
    # ... and every slot restarted at t = 10 on the stream's next scenarios.
    assert env.state.t.tolist() == [10, 10, 10] and not env.state.done.any()
    nxt = ScenarioStream(len(ids), seed=0)
    nxt.next(3)
    expected = nxt.next(3)
    assert torch.equal(env.slot_scenario, expected)
    assert env.sim.scenario.scenario_id == tuple(ids[i] for i in expected.tolist())


def test_terminal_ends_carry_no_bootstrap(procedural_store):
    reader = ScenarioStore(procedural_store)
    sc = reader.load("train", reader.ids("train"))
    cfg = PPOConfig(num_envs=4)
    env = TrainingEnvs(ScenarioBank(sc, cfg.sim_config()), 4, 0, cfg, TokenLayout.for_dynamics("bicycle"))
    hard_left = torch.tensor([[6.0, 0.3]]).expand(4, 2)  # full throttle, full lock: offroad soon
    for _ in range(80):
        out = env.step(hard_left)
        if out.ended.any():
            break
    assert out.ended.any() and not out.truncated[out.ended].any()
    assert out.final_tokens is None
    assert (out.finished["offroad"] | out.finished["collision"]).all()


# --------------------------------------------------------------------------- the policy


@pytest.mark.parametrize("param", BETA_PARAMS)
def test_the_policy_head_acts_with_the_beta_mean_inside_the_bounds(param):
    torch.manual_seed(0)
    model = EasyChauffeur("tiny", "bicycle", beta_offset=1.0, head="policy", beta_param=param).eval()
    values = torch.zeros(3, 4, 7)
    values[:, :, 1] = torch.tensor([1.0, 5.0, -3.0, 10.0])
    mask = torch.ones(3, 4, dtype=torch.bool)
    dist = model.policy(model.encoder(values, mask))
    assert (dist.concentration1 >= 1).all() and (dist.concentration0 >= 1).all()  # the +1 offset
    action = model.act(values, mask)
    assert torch.allclose(action, model.low + dist.mean * (model.high - model.low))
    assert (action >= model.low).all() and (action <= model.high).all()
    assert torch.allclose(model.to_unit(model.to_action(dist.mean)), dist.mean, atol=1e-6)


def test_the_il_mean_policy_starts_as_the_il_head(il_checkpoint):
    cfg = PPOConfig(beta_param="il-mean", beta_offset=0.0, init_std=(0.4, 0.004))
    model, _, _ = load_init(cfg, il_checkpoint, torch.device("cpu"))
    il, _, _ = load_model(il_checkpoint)
    g = torch.Generator().manual_seed(1)
    values = torch.randn(5, 10, 7, generator=g) * 5
    values[..., 0] = torch.randint(0, 4, (5, 10), generator=g).float()
    mask = torch.rand(5, 10, generator=g) < 0.8
    with torch.no_grad():
        expected = torch.minimum(torch.maximum(il(values, mask), il.low), il.high)
        assert torch.allclose(model.act(values, mask), expected, atol=1e-5)
        std = model.policy(model.encoder(values, mask)).stddev * (model.high - model.low)
    # the spread starts where init_std puts it (std at the mean 0.5; the means here are near 0.5)
    assert torch.allclose(std.mean(0), torch.tensor([0.4, 0.004]), rtol=0.1), std.mean(0)


@pytest.mark.slow  # seconds: left out of the quick tier
def test_distilled_heads_follow_the_il_head(procedural_store, il_checkpoint):
    reader = ScenarioStore(procedural_store)
    sc = reader.load("train", reader.ids("train"))
    cfg = PPOConfig(init_heads="distill", distill_steps=400, beta_param="mean-concentration", num_envs=12)
    model, layout, _ = load_init(cfg, il_checkpoint, torch.device("cpu"))
    bank = ScenarioBank(sc, cfg.sim_config())
    sim = bank.simulator(torch.arange(12))
    values, mask = compact(*(lambda t: (t.values, t.mask))(observe(sim, sim.reset(), layout)), layout)

    def gap():
        with torch.no_grad():
            model.head = "il"
            il = model.act(values, mask)
            model.head = "policy"
            return (model.act(values, mask) - il).abs().mean(0)

    before = gap()
    info = distill_heads(model, bank, layout, cfg, torch.device("cpu"))
    after = gap()
    assert info["samples"] > 12  # one deterministic IL episode per scenario (this random model ends them early)
    assert (after < 0.5 * before).all() and after[1] < 0.003, (before, after)
    with torch.no_grad():  # the spread it aims for: std 0.5 m/s² and 0.005 1/m, within a factor 2
        std = model.policy(model.encoder(values, mask)).stddev.mean(0) * (model.high - model.low)
    assert (std > torch.tensor([0.25, 0.0025])).all() and (std < torch.tensor([1.0, 0.01])).all(), std


# --------------------------------------------------------------------------- the run


@pytest.mark.slow
def test_a_ppo_run_writes_its_logs_and_plugs_into_the_evaluator(procedural_store, il_checkpoint, tmp_path):
    out = tmp_path / "ppo"
    res = _ok(_ppo_args(procedural_store, il_checkpoint, out))
    assert "4 iterations, 192 env-steps" in res.output and "validation AR[95:75]" in res.output
    rows = list(csv.DictReader((out / "iterations.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [48, 96, 144, 192]
    for key in ("return", "AR[95:75]", "OR", "CR", "PR", "pg_loss", "value_loss", "entropy", "approx_kl", "clipfrac",
                "explained_variance", *TIMING):  # fmt: skip
        assert key in rows[0]
    assert [int(r["updates"]) for r in rows] == [3, 3, 3, 3]  # 48 samples in minibatches of at most 16
    val = list(csv.DictReader((out / "validation.csv").open()))
    assert [int(r["iteration"]) for r in val] == [0, 2, 4]  # 0: the initial policy
    config = json.loads((out / "config.json").read_text())
    assert config["policy"] == "ppo" and config["init"] == str(il_checkpoint) and config["code_version"]
    assert config["config"]["critic"] == "small" and config["config"]["beta_param"] == PPOConfig().beta_param
    model, _, ck = load_model(out / "checkpoint")
    assert ck["policy"] == "ppo" and ck["head"] == "policy" and model.head == "policy"
    il, _, _ = load_model(il_checkpoint)
    trained, init = model.state_dict(), il.state_dict()
    assert not torch.equal(trained["encoder.query"], init["encoder.query"])  # the encoder trains
    assert not torch.equal(trained["il_head.0.weight"], init["il_head.0.weight"])  # il-mean: the IL head is the mean
    assert (out / "best" / "config.json").is_file() and (out / "curves.png").is_file()
    res = _ok(["eval", "--store", str(procedural_store), "--planners", str(out / "checkpoint"), "--device", "cpu",
               "--agents", "reactive", "--out", str(tmp_path / "ev")])  # fmt: skip
    assert "| ppo-bicycle:ppo | bicycle |" in res.output


def _strip(path):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(path.open())]


@pytest.mark.slow
def test_resume_continues_bit_for_bit(procedural_store, il_checkpoint, tmp_path):
    extra = ["--train-agents", "reactive", "--val-every", "0", "--reward-scaling", "return-std", "--anchor-coef", "0.1"]
    _ok(_ppo_args(procedural_store, il_checkpoint, tmp_path / "straight", *extra))
    _ok(_ppo_args(procedural_store, il_checkpoint, tmp_path / "split", *extra, "--stop-after-iterations", "3"))
    first = json.loads((tmp_path / "split" / "summary.json").read_text())
    assert first["iterations"] == 3 and first["stopped_early"]
    res = runner.invoke(app, _ppo_args(procedural_store, il_checkpoint, tmp_path / "split", *extra))
    assert res.exit_code == 2 and "--resume" in res.output
    _ok(_ppo_args(procedural_store, il_checkpoint, tmp_path / "split", *extra, "--resume"))
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("straight", "split"))
    assert a["iterations"] == b["iterations"] == 4
    assert a["weights_sha256"] == b["weights_sha256"]
    assert _strip(tmp_path / "straight" / "iterations.csv") == _strip(tmp_path / "split" / "iterations.csv")


@pytest.mark.slow  # seconds: left out of the quick tier
def test_bad_ppo_input_is_one_line_with_exit_2(procedural_store, il_checkpoint, tmp_path):
    subset = tmp_path / "subset.json"
    subset.write_text(json.dumps({"ids": [ScenarioStore(procedural_store).ids("train")[0], "nope-1"]}))
    delta = tmp_path / "delta"
    save_checkpoint(delta, EasyChauffeur("tiny", "delta"), TokenLayout.for_dynamics("delta"), {"policy": "il"})
    paper = tmp_path / "paper"
    save_checkpoint(paper, EasyChauffeur("paper", "bicycle"), TokenLayout.for_dynamics("bicycle"), {"policy": "il"})
    nan = tmp_path / "nan"
    broken = EasyChauffeur("tiny", "bicycle")
    with torch.no_grad():
        broken.value_head[-1].bias.fill_(float("nan"))
    save_checkpoint(nan, broken, TokenLayout.for_dynamics("bicycle"), {"policy": "il"})
    cases = (
        (il_checkpoint, ["--subset", str(subset)], "'nope-1'"),
        (delta, [], "PPO needs bicycle"),
        (paper, [], "is a 'paper' model"),
        (tmp_path / "missing", [], "not a checkpoint"),
        (il_checkpoint, ["--num-envs", "1000000000"], "GiB"),
        (il_checkpoint, ["--beta-param", "gauss"], "--beta-param"),
        (il_checkpoint, ["--beta-param", "il-mean", "--init-heads", "distill"], "nothing to distill"),
        (il_checkpoint, ["--reward.w-speed", "fast"], "--reward.w-speed"),
        (il_checkpoint, ["--reward.progress-cap", "2"], "--reward.progress-cap"),
        (nan, [], "iteration 0: non-finite value_loss"),
    )
    for init, extra, needle in cases:
        out = tmp_path / f"run-{needle[:6].strip()}"
        res = runner.invoke(app, _ppo_args(procedural_store, init, out, *extra))
        assert res.exit_code == 2 and needle in res.output and "Traceback" not in res.output, (extra, res.output)
        assert len(res.output.strip().splitlines()) == 1, res.output
    res = runner.invoke(app, ["train", "ppo", "--store", str(procedural_store), "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--init is required" in res.output


@pytest.mark.slow
def test_two_gloo_processes_end_with_identical_weights(procedural_store, il_checkpoint, tmp_path):
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "cli",
           *_ppo_args(procedural_store, il_checkpoint, run, "--val-every", "0")]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    digests = [json.loads((run / "ranks" / f"rank-{r}.json").read_text()) for r in (0, 1)]
    assert digests[0]["world"] == 2 and digests[0]["sha256"] == digests[1]["sha256"]
    rows = list(csv.DictReader((run / "iterations.csv").open()))
    assert [int(r["env_steps"]) for r in rows] == [48, 96, 144, 192]  # 2 ranks x 3 slots x 8 steps
    il, _, _ = load_model(il_checkpoint)
    model, _, _ = load_model(run / "checkpoint")
    assert not torch.equal(model.state_dict()["encoder.query"], il.state_dict()["encoder.query"])


@pytest.mark.slow
def test_bench_ppo_prints_a_row_per_preset_and_env_count(procedural_store):
    args = ["bench", "ppo", "--store", str(procedural_store), "--envs", "4,8", "--iterations", "2", "--device", "cpu"]
    res = _ok([*args, "--slots", "16,32,64", "--preset", "tiny,fast", "--epochs", "2", "--critic", "small"])
    mem = {int(line.split("|")[1]): [float(c.replace(",", "")) for c in line.split("|")[2:-1]]
           for line in res.output.splitlines() if line.startswith(("| 16 |", "| 32 |", "| 64 |"))}  # fmt: skip
    (r16, s16, b16, _), (r32, s32, _, _), (r64, s64, b64, _) = mem[16], mem[32], mem[64]
    assert r16 < r32 < r64 and s16 <= s32 <= s64 and s16 < s64 and b16 == b64  # the buffer does not grow with A
    assert r64 - r32 == pytest.approx(2 * (r32 - r16), abs=2)  # linear in the slots (KB, rounded)
    rows = [[c.strip() for c in line.split("|")[1:-1]] for line in res.output.splitlines()
            if line.startswith(("| tiny |", "| fast |"))]  # fmt: skip
    assert [(r[0], r[3]) for r in rows] == [("tiny", "4"), ("tiny", "8"), ("fast", "4"), ("fast", "8")], res.output
    for r in rows:
        assert r[1] == "small" and r[2].startswith("2 x 1 (")  # 32 samples or fewer: one minibatch per epoch
        rates = [float(c.replace(",", "")) for c in r[4:8]]
        assert all(x > 0 for x in rates), r  # four positive rates
        rounding = 0.5 / rates[3] + 0.5 / rates[0]  # the rates are printed to whole steps/s
        ratio = rates[3] / rates[0]  # end to end / sim, printed to 2 decimals from the unrounded rates
        assert abs(float(r[8]) - ratio) <= 0.005 + rounding * ratio + 1e-9, r
        assert float(r[9].removesuffix(" h")) == pytest.approx(16e6 / rates[3] / 3600, rel=rounding + 0.01)


@pytest.mark.slow
def test_resume_before_the_first_checkpoint_starts_the_same_run_over(procedural_store, il_checkpoint, tmp_path):
    extra = ["--val-every", "0"]
    _ok(_ppo_args(procedural_store, il_checkpoint, tmp_path / "straight", *extra))
    lost = tmp_path / "lost"
    _ok(_ppo_args(procedural_store, il_checkpoint, lost, *extra, "--stop-after-iterations", "2"))
    shutil.rmtree(lost / "checkpoint")  # as if killed before the first checkpoint was written
    _ok(_ppo_args(procedural_store, il_checkpoint, lost, *extra, "--resume"))
    a, b = (json.loads((tmp_path / d / "summary.json").read_text()) for d in ("straight", "lost"))
    assert b["iterations"] == 4 and a["weights_sha256"] == b["weights_sha256"]
    assert _strip(tmp_path / "straight" / "iterations.csv") == _strip(lost / "iterations.csv")
