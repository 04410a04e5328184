"""`ecd train ppo`: PPO with a Beta policy in the batched simulator (EasyChauffeur-PPO).

The algorithm, top to bottom (cleanrl's layout; SPEC §4, §5). `run` is the loop over its named
steps, each a function below with its inputs and outputs in its signature: `open_run_folder`,
`build_learner`, `start` or `resume`, then per iteration `collect_rollout`, `compute_advantages`,
`update_policy`, `iteration_log` and `save_and_validate`.

0. Configuration: `PPOConfig` (fingerprinted) and `PPOControl` (data, run folder, how long this
   invocation may go), with the presets' training scales (pipeline/training/ppo_config.py).
1. Start from an IL checkpoint: its encoder and token layout, and (`beta_param` il-mean, the
   default) its IL head as the Beta policy's mean, so PPO starts where IL is; or a fresh (or
   distilled, `init_heads`) policy head (alpha-beta: the paper). The value has an encoder of its
   own, a small late-fusion one by default (`critic`). Dropout is off throughout (a PPO ratio needs the same network at
   rollout and update). `load_init`, `ActorCritic`, `distill_heads`, `param_groups`:
   pipeline/training/ppo_policy.py. docs/ppo.md gives the reasons for every default.
2. The K training scenarios of the subset manifest become a `ScenarioBank` (sim/bank.py). N
   environment slots run in one batched `Simulator`; a slot whose episode ends draws its next
   scenario from the K (a seeded stream of shuffled passes over them) and restarts alone
   (`TrainingEnvs`, pipeline/training/ppo_envs.py; the memory the slots need is checked first,
   pipeline/training/memory.py).
3. Rollout: `rollout_steps` steps of every slot. Per step: tokens of the N states, the encoder
   passes (in runs of similar token counts, `token_buckets`), Beta(α, β) per action dimension
   on [0, 1] (model/network.py BETA_PARAMS), a sample mapped to the action bounds, a simulator
   step, the reward of SPEC §2 (sim/reward.py; `reward_scaling` return-std divides it by the running
   spread of the discounted return, pipeline/training/reward_scale.py).
   An episode ends at t = 90 (a time limit: truncation), at the first collision or offroad when
   `end_on_collision`/`end_on_offroad` (terminal), or at arrival when `end_on_arrival` (treated
   as a truncation: arriving is not an MDP terminal, the world goes on). A truncated episode's
   last reward gets γ·V(its final state) added (the value bootstrap), then the slot resets.
4. GAE(γ, λ) over the rollout, the value of the state after the rollout bootstrapping the rest
   (`gae`, pipeline/training/ppo_loss.py).
5. Update: `epochs` passes over the N·rollout_steps samples in minibatches of at most
   `minibatch_size`: clipped surrogate, value loss (optionally clipped), entropy bonus,
   loss = L_pg + ent_coef·(−entropy) + value_coef·L_value (`ppo_loss`, pipeline/training/ppo_loss.py;
   the paper's table gives w_ent, w_value = 1, 0.01; SPEC §5; optionally + anchor_coef·KL(π ‖ π_start),
   a pull towards the starting policy, its weight fixed, annealed or adapted to a KL target and its KL
   full or of the mean alone; optionally + bc_coef·IL's L1 on the K scenarios' token rows,
   pipeline/training/ppo_bc.py), global gradient-norm clipping, Adam
   (the policy's mean at lr, the critic at value_lr, il-mean's spread at spread_lr); an optional
   target-KL stop. The first `value_warmup` iterations train the value only.
6. Logging: a row of iterations.csv (and TensorBoard, in the groups charts, losses and speed; one
   name per quantity: the PPOLoss terms are the CSV's columns), validation every val_every iterations,
   checkpoints, the curves (pipeline/viz/training_curves.py); at the end each rank's weight digest
   and the summary (pipeline/util/trainer_shared.py finish_run).

Everything runs on the simulator's device as batched tensors: no per-environment Python, no
numpy round trips (one host sync per step: did any episode end; one per iteration: is every
reward finite).

Multi-process (torchrun, DDP): each rank simulates num_envs / world slots with its own scenario
stream, gradients are averaged, rank 0 logs (statistics summed over ranks) and validates.

Rank 0 writes:

    RUN/config.json           resolved configuration, inputs (store, subset, init), code version
    RUN/iterations.csv        per iteration: env-steps, finished episodes' return and AR/OR/CR/PR,
                              losses, approx-KL, clip fraction, explained variance, env-steps/s
                              (rollout, update, end to end)
    RUN/validation.csv        closed-loop validation through the evaluator every val_every iterations, on
                              val_split (or its val_subset manifest: held-out training scenarios)
    RUN/curves.png            return, training and validation AR against env-steps
    RUN/checkpoint/           the latest checkpoint (atomic; `ecd eval --planners RUN/checkpoint`)
    RUN/best/                 the checkpoint with the best validation AR so far
    RUN/tensorboard/          the same scalars, when TensorBoard is installed
    RUN/ranks/rank-K.json     each rank's final weight digest (identical across ranks)

`--resume` continues RUN/checkpoint bit for bit: weights, optimiser, every RNG stream (torch's, the
scenario stream's) and the in-flight episodes (each slot's scenario and simulator state) are in
its trainer state. So does a run killed anywhere, a checkpoint half written included (the last
good one is put back in place, `recover_checkpoint`; the logs are cut back to its iteration):
tests/test_ppo_resume.py.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import nn

from model.checkpoint import load_model, load_trainer, read_config, recover_checkpoint, save_checkpoint
from model.tokens import TOKEN_WIDTH, TokenLayout
from pipeline.episodes.episode_runner import validate
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.store.subset import subset_ids
from pipeline.tokens.shards import load_shards, read_manifest
from pipeline.training.memory import check_env_memory
from pipeline.training.ppo_bc import BCRows
from pipeline.training.ppo_config import PPOConfig, PPOControl
from pipeline.training.ppo_envs import TrainingEnvs
from pipeline.training.ppo_loss import gae, ppo_loss
from pipeline.training.ppo_policy import (
    ActorCritic,
    clip_gradients,
    clip_groups,
    distill_heads,
    load_init,
    param_groups,
)
from pipeline.training.reward_scale import ReturnScale
from pipeline.util.atomic import write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.stage_choices import HeadInit, RewardScaling
from pipeline.util.tensorboard import Board
from pipeline.util.trainer_shared import (
    Dist,
    append_csv,
    best_validation,
    finish_run,
    init_distributed,
    report_line,
    rng_states,
    set_rng_states,
    truncate_csv,
)
from pipeline.viz.training_curves import plot_ppo_curves
from sim.bank import ScenarioBank
from sim.choices import Protocol
from sim.protocol import metrics, primary

# iterations.csv's loss columns: the PPOLoss terms, averaged over an update's minibatches
LOSS_COLUMNS = ("pg_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "anchor_kl")


def bc_rows(tokens_dir: Path, ids: list[str], layout, dynamics, seed: int, device) -> BCRows:
    """The BC term's rows: those of the K scenarios `ids` in the token shards at tokens_dir, which
    must hold the init checkpoint's layout and PPO's action space."""
    shards = load_shards(Path(tokens_dir), set(ids))
    man = shards.manifest
    if man["dynamics"] is not dynamics:
        raise InputError(f"{tokens_dir}: --bc-tokens hold {man['dynamics']} actions; PPO acts in {dynamics}")
    if man["layout"].to_dict() != layout.to_dict():
        raise InputError(f"{tokens_dir}: --bc-tokens have another token layout than the init checkpoint's")
    if shards.tokens.shape[0] == 0:
        raise InputError(f"{tokens_dir}: --bc-tokens hold no row of the {len(ids)} training scenarios")
    scenarios = len(set(shards.scenario_id))
    return BCRows(shards.tokens, shards.mask, shards.action, scenarios, layout, dynamics, seed, device)


def adapt_anchor(coef: float, kl: float, target: float) -> float:
    """The anchor's next weight under --anchor-target (PPO's adaptive KL penalty, Schulman et al.
    2017): doubled when the iteration's mean anchor KL exceeded 1.5·target, halved below target/1.5."""
    if kl > 1.5 * target:
        return coef * 2.0
    if kl < target / 1.5:
        return coef / 2.0
    return coef


def _last_good(out: Path) -> str:
    path = out / "checkpoint" / "config.json"
    if not path.is_file():
        return "stopped before the first checkpoint"
    iteration = read_config(out / "checkpoint").get("iteration")
    return f"stopped; the last good checkpoint is {out / 'checkpoint'} (iteration {iteration})"


@dataclass(frozen=True)
class RunFolder:
    """What the set-up settled: the processes, the K scenarios, the fingerprint and the run folder."""

    control: PPOControl  # resume=False when a resumed run had no checkpoint yet (it starts over)
    dist: Dist
    reader: ScenarioStore
    ids: list[str]  # the K training scenarios
    envs: int  # environment slots of this process
    key: str  # the run's fingerprint
    init_cfg: dict  # the init checkpoint's record

    @property
    def out(self) -> Path:
        return Path(self.control.out)

    @property
    def store(self) -> Path:
        return Path(self.control.store)


@dataclass
class Learner:
    """The trained networks, their optimiser and the environments they act in."""

    model: nn.Module  # EasyChauffeur: encoder, IL head, policy and value heads
    layout: TokenLayout
    policy: ActorCritic  # the model with its critic (and anchor) as one module
    net: nn.Module  # the policy, wrapped in DDP on several processes
    opt: torch.optim.Optimizer
    clipped: list  # the parameter groups whose gradient norms are clipped (each on its own or together)
    env: TrainingEnvs
    scale: ReturnScale | None  # reward_scaling return-std: the running spread of the return
    bc: BCRows | None  # bc_coef > 0: the BC term's rows of the K scenarios
    memory: dict  # what the slots need (config.json)
    distill: dict | None  # init_heads distill: how the heads were fitted (config.json)


@dataclass
class Clock:
    """Where training stands (a checkpoint's trainer state holds it)."""

    iteration: int = 0
    env_steps: int = 0
    anchor_coef: float = 0.0  # --anchor-target: the anchor's weight, adapted after every iteration
    this_run: int = 0  # iterations of this invocation
    start: float = field(default_factory=time.perf_counter)


@dataclass
class Rollout:
    """rollout_steps steps of every slot: (T, N, ...) tensors, the episodes that finished in them."""

    values: torch.Tensor  # (T, N, tokens, TOKEN_WIDTH)
    mask: torch.Tensor  # (T, N, tokens) bool
    unit: torch.Tensor  # (T, N, action_dim) the actions on [0, 1]
    logp: torch.Tensor  # (T, N)
    value: torch.Tensor  # (T, N)
    reward: torch.Tensor  # (T, N), the truncation bootstrap added
    done: torch.Tensor  # (T, N) 1.0 where the episode ended after the step
    finished: list[dict[str, torch.Tensor]] = field(default_factory=list)
    seconds: float = 0.0

    @classmethod
    def allocate(cls, steps: int, envs: int, layout: TokenLayout, action_dim: int, device) -> Rollout:
        n_tok = layout.num_tokens
        zeros = [torch.zeros(steps, envs, device=device) for _ in range(4)]
        return cls(torch.zeros(steps, envs, n_tok, TOKEN_WIDTH, device=device),
                   torch.zeros(steps, envs, n_tok, dtype=torch.bool, device=device),
                   torch.zeros(steps, envs, action_dim, device=device), *zeros)  # fmt: skip


@dataclass
class Update:
    """One update's losses (means over its minibatches) and how it went."""

    losses: dict[str, float]  # the PPOLoss terms of LOSS_COLUMNS (and bc_loss with the BC term)
    updates: int  # optimiser steps
    anchor_coef: float  # the anchor's weight it used
    seconds: float


def run(cfg: PPOConfig, control: PPOControl, progress: Progress | None = None) -> dict:
    """Train (or go on training) the run in control.out; its summary."""
    folder = open_run_folder(cfg, control)
    dist = folder.dist
    learner = build_learner(cfg, folder)
    clock = resume(cfg, folder, learner) if folder.control.resume else start(cfg, folder, learner)
    board = Board(folder.out, dist.main)
    buffer = Rollout.allocate(cfg.rollout_steps, folder.envs, learner.layout, cfg.dynamics.action_dim, dist.device)
    if dist.main and cfg.val_every and clock.iteration == 0:  # where PPO starts from, for the curves and RUN/best
        validate_start(cfg, folder, learner)
    dist.barrier()
    clock.start, stopped = time.perf_counter(), False
    while clock.iteration < cfg.iterations:
        rollout = collect_rollout(cfg, folder, learner, buffer, clock.iteration)
        advantages, returns = compute_advantages(cfg, learner, rollout)
        update = update_policy(cfg, folder, learner, rollout, advantages, returns, clock)
        clock.iteration, clock.this_run = clock.iteration + 1, clock.this_run + 1
        clock.env_steps += rollout.reward.numel() * dist.world
        log = iteration_log(cfg, folder, learner, rollout, returns, update)
        over, last = should_stop(folder, clock), clock.iteration >= cfg.iterations
        stopped = over and not last
        save = last or over or clock.iteration % cfg.checkpoint_every == 0
        validate_now = bool(cfg.val_every) and (clock.iteration % cfg.val_every == 0 or last)
        save_and_validate(cfg, folder, learner, clock, log, board, progress, save=save, validate=validate_now)
        dist.barrier()
        if over:
            break
    summary = {"iterations": clock.iteration, "env_steps": clock.env_steps,
               "seconds": round(time.perf_counter() - clock.start, 2), "stopped_early": stopped}  # fmt: skip
    return finish_run(folder.out, dist, learner.policy, summary)


# ---------------------------------------------------------------------------- set-up: data and run folder


def open_run_folder(cfg: PPOConfig, control: PPOControl) -> RunFolder:
    """The processes, the K scenarios and the run's fingerprint; the run folder claimed (a resumed
    run's half-written checkpoint put back, a run without a checkpoint yet started over)."""
    store, out = Path(control.store), Path(control.out)
    dist = init_distributed(control.device)
    if cfg.num_envs % dist.world:
        raise InputError(f"--num-envs {cfg.num_envs} must divide among {dist.world} processes")
    reader = ScenarioStore(store)
    ids = subset_ids(reader.ids(control.split), control.subset, control.split, store)
    init_cfg = read_config(control.init)
    keyed = {"config": cfg.to_dict(), "store": store_hash(store), "ids": ids,
             "init": init_cfg.get("fingerprint") or str(Path(control.init).resolve())}  # fmt: skip
    if cfg.bc_tokens is not None:  # the BC rows by their content (a run without BC keeps its old fingerprint)
        keyed["bc_tokens"] = read_manifest(Path(cfg.bc_tokens))["fingerprint"]
    key = fingerprint(keyed)
    claim_output_dir(out, "config.json", key, "a training run", resume=control.resume, take_lock=dist.main)
    if control.resume and dist.main:  # a run killed while saving: its last good checkpoint back in place
        for name in ("checkpoint", "best"):
            recover_checkpoint(out / name)
    dist.barrier()
    if control.resume and not (out / "checkpoint" / "trainer.pt").is_file():
        # Interrupted before its first checkpoint: nothing to continue, so the same run starts over
        # (its logs held only rows of the lost iterations).
        control = replace(control, resume=False)
        if dist.main:
            for name in ("iterations.csv", "validation.csv"):
                (out / name).unlink(missing_ok=True)
    dist.barrier()
    return RunFolder(control, dist, reader, ids, cfg.num_envs // dist.world, key, init_cfg)


# ---------------------------------------------------------------------------- set-up: policy, envs, optimiser


def build_learner(cfg: PPOConfig, folder: RunFolder) -> Learner:
    """The policy from the init checkpoint (seeded), the K scenarios' environments, the optimiser."""
    device, dist = folder.dist.device, folder.dist
    torch.manual_seed(cfg.seed)
    model, layout, _ = load_init(cfg, Path(folder.control.init), device)
    if cfg.beta_param != "il-mean":  # PPO trains the encoder, the policy and the value heads (il-mean: the IL head too)
        model.il_head.requires_grad_(False)
    bank = ScenarioBank(folder.reader.load(folder.control.split, folder.ids, device=device), cfg.sim_config())
    memory = check_env_memory(bank, folder.envs, cfg, layout, device)
    distill = distill_heads(model, bank, layout, cfg, device) if cfg.init_heads is HeadInit.DISTILL else None
    anchor = copy.deepcopy(model) if cfg.anchor_coef > 0 else None  # the start, before any training or resume
    policy = ActorCritic(model, layout, cfg.critic, cfg.token_buckets, anchor, cfg.anchor_kl).to(device)
    bc = None
    if cfg.bc_coef:
        bc = bc_rows(Path(cfg.bc_tokens), folder.ids, layout, cfg.dynamics, cfg.seed * 7_919 + dist.rank, device)
    net = nn.parallel.DistributedDataParallel(policy) if dist.world > 1 else policy
    opt = torch.optim.Adam(param_groups(policy, cfg), eps=1e-5)
    clipped = clip_groups(policy, cfg.grad_clip)  # each group's gradient norm clipped on its own
    env = TrainingEnvs(bank, folder.envs, cfg.seed * 1_000_003 + dist.rank, cfg, layout)
    scale = ReturnScale(folder.envs, cfg.gamma, device) if cfg.reward_scaling is RewardScaling.RETURN_STD else None
    return Learner(model, layout, policy, net, opt, clipped, env, scale, bc, memory, distill)


def start(cfg: PPOConfig, folder: RunFolder, learner: Learner) -> Clock:
    """A new run: its record RUN/config.json (rank 0), the clock at 0."""
    if folder.dist.main:
        store, control = folder.store, folder.control
        folder.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(folder.out / "config.json", {
            "fingerprint": folder.key, "policy": "ppo", "config": cfg.to_dict(), "store": str(store),
            "store_manifest_sha256": store_hash(store), "split": control.split,
            "subset": str(control.subset) if control.subset else None, "scenarios": len(folder.ids),
            "init": str(control.init),
            "init_config": {k: folder.init_cfg.get(k) for k in ("fingerprint", "run", "step")},
            "world_size": folder.dist.world, "memory": learner.memory, "distill": learner.distill,
            "code_version": code_version(), "layout": learner.layout.to_dict(), "sim": cfg.sim_config().to_dict(),
        })  # fmt: skip
    return Clock(anchor_coef=float(cfg.anchor_coef))


def resume(cfg: PPOConfig, folder: RunFolder, learner: Learner) -> Clock:
    """RUN/checkpoint back: weights, critic, optimiser, this rank's envs, return scale and RNG; the
    logs cut back to its iteration."""
    out, dist, device = folder.out, folder.dist, folder.dist.device
    loaded, _, _ = load_model(out / "checkpoint", device)
    learner.model.load_state_dict(loaded.state_dict())
    trainer = load_trainer(out / "checkpoint")
    if learner.policy.critic_encoder is not None:
        learner.policy.critic_encoder.load_state_dict(trainer["critic"])
    learner.opt.load_state_dict(trainer["optimizer"])
    clock = Clock(int(trainer["iteration"]), int(trainer["env_steps"]),
                  float(trainer.get("anchor_coef", float(cfg.anchor_coef))))  # fmt: skip
    ranks = trainer["ranks"]
    if len(ranks) != dist.world:
        raise InputError(f"{out}: the run was made with {len(ranks)} processes, not {dist.world}")
    mine = ranks[dist.rank]
    learner.env.load_state_dict(mine["env"])
    if learner.scale is not None:
        learner.scale.load_state_dict(mine["scale"])
    set_rng_states(mine["rng"], device)
    if dist.main:
        for name in ("iterations.csv", "validation.csv"):
            truncate_csv(out / name, clock.iteration, "iteration")
    return clock


def validate_policy(cfg: PPOConfig, folder: RunFolder, learner: Learner) -> dict:
    """Closed-loop validation through the evaluator (outside the training RNG)."""
    return validate(learner.model, learner.layout, folder.store, cfg.val_split, cfg.val_limit, cfg.val_agents,
                    cfg.val_idm, cfg.val_protocol, folder.dist.device, "ppo",
                    Path(cfg.val_subset) if cfg.val_subset else None)  # fmt: skip


def validate_start(cfg: PPOConfig, folder: RunFolder, learner: Learner) -> None:
    """Iteration 0's validation row and RUN/best: the policy PPO starts from."""
    out = folder.out
    val = validate_policy(cfg, folder, learner)
    truncate_csv(out / "validation.csv", -1, "iteration")
    append_csv(out / "validation.csv", [{"iteration": 0, "env_steps": 0, **val}])
    info = {"policy": "ppo", "iteration": 0, "env_steps": 0, "run": str(out), "fingerprint": folder.key}
    save_checkpoint(out / "best", learner.model, learner.layout, {**info, "validation": val})


# ---------------------------------------------------------------------------- the loop's steps


def collect_rollout(cfg: PPOConfig, folder: RunFolder, learner: Learner, buffer: Rollout, iteration: int) -> Rollout:
    """rollout_steps steps of every slot into `buffer` (sampled actions, rewards, values)."""
    t0 = time.perf_counter()
    learner.model.eval()
    buffer.finished = []
    env, policy, scale = learner.env, learner.policy, learner.scale
    with torch.no_grad():
        for k in range(cfg.rollout_steps):
            values, mask = env.observe()
            buffer.values[k], buffer.mask[k] = values, mask
            unit, logp, _, value = policy(values, mask)
            step = env.step(learner.model.to_action(unit))
            reward = step.reward if scale is None else scale(step.reward, step.ended)
            if step.final_tokens is not None:  # bootstrap the time limit (and arrival) with V(final state)
                _, _, _, v_final = policy(*step.final_tokens)
                reward = reward.index_add(0, torch.nonzero(step.truncated, as_tuple=True)[0], cfg.gamma * v_final)
            if step.finished is not None:
                buffer.finished.append(step.finished)
            buffer.unit[k], buffer.logp[k], buffer.value[k] = unit, logp, value
            buffer.reward[k], buffer.done[k] = reward, step.ended.to(torch.float32)
        if not bool(torch.isfinite(buffer.reward).all()):
            raise InputError(f"{folder.out}: iteration {iteration}: non-finite reward; {_last_good(folder.out)}")
    buffer.seconds = time.perf_counter() - t0
    return buffer


def compute_advantages(cfg: PPOConfig, learner: Learner, rollout: Rollout) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, returns), each (T, N): GAE(γ, λ), the value of the state after the rollout
    bootstrapping the rest."""
    t0 = time.perf_counter()
    with torch.no_grad():
        _, _, _, next_value = learner.policy(*learner.env.observe())
        out = gae(rollout.reward, rollout.value, rollout.done, next_value, cfg.gamma, cfg.gae_lambda)
    rollout.seconds += time.perf_counter() - t0
    return out


def update_policy(cfg: PPOConfig, folder: RunFolder, learner: Learner, rollout: Rollout, advantages: torch.Tensor,
                  returns: torch.Tensor, clock: Clock) -> Update:  # fmt: skip
    """`epochs` passes over the rollout in minibatches: PPO's loss (+ the anchor's, + BC's), clipped
    gradients, Adam; a target-KL stop. The value alone during the warm-up."""
    t0, out, iteration = time.perf_counter(), folder.out, clock.iteration
    learner.model.train()
    b, n_tok = rollout.reward.numel(), learner.layout.num_tokens
    f_values, f_mask = rollout.values.view(b, n_tok, TOKEN_WIDTH), rollout.mask.view(b, n_tok)
    f_unit, f_logp, f_adv = rollout.unit.view(b, -1), rollout.logp.view(b), advantages.view(b)
    f_ret, f_val = returns.view(b), rollout.value.view(b)
    policy_on = 0.0 if iteration < cfg.value_warmup else 1.0
    anchor_coef = clock.anchor_coef if cfg.anchor_target is not None else cfg.anchor_weight(clock.env_steps)
    sums, bc_sum, updates = dict.fromkeys(LOSS_COLUMNS, 0.0), 0.0, 0
    for _epoch in range(cfg.epochs):
        for mb in torch.randperm(b, device=folder.dist.device).chunk(math.ceil(b / cfg.minibatch_size)):
            _, new_logp, entropy, new_value, *kl = learner.net(f_values[mb], f_mask[mb], f_unit[mb],
                                                               learner.policy.anchor is not None)  # fmt: skip
            loss = ppo_loss(new_logp, f_logp[mb], f_adv[mb], new_value, f_val[mb], f_ret[mb], entropy,
                            clip=cfg.clip, clip_value=cfg.clip_value, norm_adv=cfg.norm_adv,
                            ent_coef=cfg.ent_coef, value_coef=cfg.value_coef, policy_on=policy_on,
                            anchor_kl=kl[0] if kl else None, anchor_coef=anchor_coef)  # fmt: skip
            total = loss.total
            if learner.bc is not None:
                bc_loss = learner.bc.loss(learner.model, iteration, updates, cfg.bc_batch_size)
                total = total + policy_on * cfg.bc_coef * bc_loss
                bc_sum += float(bc_loss.detach())
                if not math.isfinite(bc_sum):
                    raise InputError(f"{out}: iteration {iteration}: non-finite BC loss; {_last_good(out)}")
            terms = loss.floats()
            for name in ("value_loss", "entropy", "pg_loss", "total"):
                if not math.isfinite(terms[name]):  # the value first: non-finite values make the advantages so
                    raise InputError(f"{out}: iteration {iteration}: non-finite {name}; {_last_good(out)}")
            learner.opt.zero_grad(set_to_none=True)
            total.backward()
            clip_gradients(learner.clipped, cfg.max_grad_norm)
            learner.opt.step()
            updates += 1
            for column in LOSS_COLUMNS:
                sums[column] += terms[column]
            if cfg.target_kl is not None and terms["approx_kl"] > 1.5 * cfg.target_kl:  # SB3's early stop
                break
        else:
            continue
        break
    if cfg.anchor_target is not None and policy_on and updates:
        clock.anchor_coef = adapt_anchor(clock.anchor_coef, sums["anchor_kl"] / updates, cfg.anchor_target)
    losses = {k: round(v / max(updates, 1), 6) for k, v in sums.items()}
    if learner.bc is not None:
        losses["bc_loss"] = round(bc_sum / max(updates, 1), 6)
    return Update(losses, updates, anchor_coef, time.perf_counter() - t0)


def iteration_log(cfg: PPOConfig, folder: RunFolder, learner: Learner, rollout: Rollout, returns: torch.Tensor,
                  update: Update) -> dict[str, dict]:  # fmt: skip
    """The iteration's log in its groups: `charts` (the finished episodes, summed over ranks),
    `losses` (and the value's fit) and `speed` (env-steps/s)."""
    charts = episode_charts(cfg, folder, rollout.finished)
    f_ret, f_val = returns.view(-1), rollout.value.view(-1)
    var = f_ret.var()
    explained = float(1 - (f_ret - f_val).var() / var) if float(var) > 0 else float("nan")
    scale = learner.scale
    losses = {**update.losses, **({"anchor_coef": round(update.anchor_coef, 6)} if cfg.anchor_target is not None
              else {}), "explained_variance": round(explained, 4), "updates": update.updates, "lr": cfg.lr,
              "reward_scale": round(float(scale.std), 6) if scale is not None else 1.0}  # fmt: skip
    samples = rollout.reward.numel() * folder.dist.world
    speed = {"sps_rollout": round(samples / rollout.seconds, 1), "sps_update": round(samples / update.seconds, 1),
             "sps": round(samples / (rollout.seconds + update.seconds), 1)}  # fmt: skip
    return {"charts": charts, "losses": losses, "speed": speed}


def episode_charts(cfg: PPOConfig, folder: RunFolder, finished: list[dict[str, torch.Tensor]]) -> dict:
    """The episodes that finished in the rollout, over all ranks: their count, mean return and
    length, and the training protocol's metrics in %."""
    protocol = Protocol.END_AT_ARRIVAL if cfg.end_on_arrival else Protocol.FULL_EPISODE
    device, train_metrics = folder.dist.device, metrics(protocol)
    if finished:  # episodes, return sum, steps sum, metric sums
        flags = {k: torch.cat([f[k] for f in finished]) for k in finished[0]}
        sums = [flags["reward"].sum(), flags["steps"].to(torch.float32).sum()]
        sums += [flags[m.column].to(torch.float32).sum() for m in train_metrics]
        ep = torch.stack([torch.tensor(float(flags["reward"].numel()), device=device), *sums])
    else:
        ep = torch.zeros(3 + len(train_metrics), device=device)
    if folder.dist.world > 1:
        torch.distributed.all_reduce(ep)
    n = int(ep[0])
    rates = {m.name: round(100 * float(ep[3 + i]) / n, 3) if n else "" for i, m in enumerate(train_metrics)}
    return {"episodes": n, "return": round(float(ep[1]) / n, 4) if n else "",
            "episode_steps": round(float(ep[2]) / n, 2) if n else "", **rates}  # fmt: skip


def should_stop(folder: RunFolder, clock: Clock) -> bool:
    """Whether this invocation's time (--max-minutes) or iterations (--stop-after-iterations) are up,
    on any rank."""
    control = folder.control
    over = control.max_minutes is not None and (time.perf_counter() - clock.start) / 60 >= control.max_minutes
    over = over or (control.stop_after_iterations is not None and clock.this_run >= control.stop_after_iterations)
    if folder.dist.world > 1:
        flag = torch.tensor([float(over)], device=folder.dist.device)
        torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
        over = bool(flag.item())
    return over


def save_and_validate(cfg: PPOConfig, folder: RunFolder, learner: Learner, clock: Clock, log: dict[str, dict],
                      board: Board, progress: Progress | None, *, save: bool, validate: bool) -> None:  # fmt: skip
    """Rank 0: the log as a row of iterations.csv and in TensorBoard by group, the progress bar, the
    validation (and RUN/best when it improves), the checkpoint with every rank's trainer state, the
    curves."""
    out, dist, device = folder.out, folder.dist, folder.dist.device
    mine = {"env": learner.env.state_dict(), "rng": rng_states(device)} if save else None
    if save and learner.scale is not None:
        mine["scale"] = learner.scale.state_dict()
    ranks = [mine]
    if save and dist.world > 1:  # every rank's trainer state (its envs, its stream, its RNG) into rank 0's checkpoint
        ranks = [None] * dist.world
        torch.distributed.all_gather_object(ranks, mine)
    if not dist.main:
        return
    row = {"iteration": clock.iteration, "env_steps": clock.env_steps}
    for group, values in log.items():
        row |= values
        board.log(values, clock.env_steps, group)
    append_csv(out / "iterations.csv", [row])
    if progress:
        ret = f"{row['return']:.2f}" if row["episodes"] else "-"
        progress(f"train ppo ({cfg.preset}) return {ret}", min(clock.env_steps, cfg.total_steps), cfg.total_steps)
    info = {"policy": "ppo", "iteration": clock.iteration, "env_steps": clock.env_steps, "run": str(out),
            "fingerprint": folder.key}  # fmt: skip
    if validate:
        val = validate_policy(cfg, folder, learner)
        vrow = {"iteration": clock.iteration, "env_steps": clock.env_steps, **val}
        append_csv(out / "validation.csv", [vrow])
        board.log(vrow, clock.env_steps, "validation")
        # RUN/best before RUN/checkpoint: a run killed between the two redoes this iteration on
        # --resume (the same validation, the same RUN/best), never skips its RUN/best
        metric = primary(cfg.val_protocol).name
        if val[metric] > best_validation(out, metric):
            save_checkpoint(out / "best", learner.model, learner.layout, {**info, "validation": val})
    if save:
        trainer = {"optimizer": learner.opt.state_dict(), "iteration": clock.iteration,
                   "env_steps": clock.env_steps, "anchor_coef": clock.anchor_coef, "ranks": ranks,
                   "critic": learner.policy.critic_state()}  # fmt: skip
        save_checkpoint(out / "checkpoint", learner.model, learner.layout, info, trainer)
        plot_ppo_curves(out)


def report(out: Path, summary: dict) -> str:
    return report_line(out, f"{summary['iterations']} iterations, {summary['env_steps']} env-steps", summary)
