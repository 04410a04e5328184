"""`ecd train ppo`: PPO with a Beta policy in the batched simulator (EasyChauffeur-PPO).

The algorithm, top to bottom (cleanrl's layout; SPEC §4, §5); `run` reads in this order:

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
6. Logging: a row of iterations.csv (and TensorBoard), validation every val_every iterations,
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
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn

from model.checkpoint import load_model, load_trainer, read_config, recover_checkpoint, save_checkpoint
from model.tokens import TOKEN_WIDTH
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

# iterations.csv's loss columns and the PPOLoss terms they average
STATS = {"pg_loss": "policy", "value_loss": "value", "entropy": "entropy", "approx_kl": "approx_kl",
         "clipfrac": "clipfrac", "anchor_kl": "anchor_kl"}  # fmt: skip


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


def run(cfg: PPOConfig, control: PPOControl, progress: Progress | None = None) -> dict:
    # ------------------------------------------------------------------------ set-up: data and run folder
    store, out = Path(control.store), Path(control.out)
    dist = init_distributed(control.device)
    device = dist.device
    if cfg.num_envs % dist.world:
        raise InputError(f"--num-envs {cfg.num_envs} must divide among {dist.world} processes")
    envs = cfg.num_envs // dist.world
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

    # ------------------------------------------------------------------------ set-up: policy, envs, optimiser
    torch.manual_seed(cfg.seed)
    model, layout, _ = load_init(cfg, Path(control.init), device)
    if cfg.beta_param != "il-mean":  # PPO trains the encoder, the policy and the value heads (il-mean: the IL head too)
        model.il_head.requires_grad_(False)
    bank = ScenarioBank(reader.load(control.split, ids, device=device), cfg.sim_config())
    memory = check_env_memory(bank, envs, cfg, layout, device)
    distill = distill_heads(model, bank, layout, cfg, device) if cfg.init_heads is HeadInit.DISTILL else None
    anchor = copy.deepcopy(model) if cfg.anchor_coef > 0 else None  # the start, before any training or resume
    policy = ActorCritic(model, layout, cfg.critic, cfg.token_buckets, anchor, cfg.anchor_kl).to(device)
    bc = None  # the BC term's rows of the K scenarios
    if cfg.bc_coef:
        bc = bc_rows(Path(cfg.bc_tokens), ids, layout, cfg.dynamics, cfg.seed * 7_919 + dist.rank, device)
    net = nn.parallel.DistributedDataParallel(policy) if dist.world > 1 else policy
    opt = torch.optim.Adam(param_groups(policy, cfg), eps=1e-5)
    clipped = clip_groups(policy, cfg.grad_clip)  # each group's gradient norm clipped on its own
    env = TrainingEnvs(bank, envs, cfg.seed * 1_000_003 + dist.rank, cfg, layout)
    scale = ReturnScale(envs, cfg.gamma, device) if cfg.reward_scaling is RewardScaling.RETURN_STD else None
    iteration, env_steps = 0, 0
    adaptive_coef = float(cfg.anchor_coef)  # --anchor-target: the anchor's weight, adapted after every iteration
    if control.resume:
        loaded, _, _ = load_model(out / "checkpoint", device)
        model.load_state_dict(loaded.state_dict())
        trainer = load_trainer(out / "checkpoint")
        if policy.critic_encoder is not None:
            policy.critic_encoder.load_state_dict(trainer["critic"])
        opt.load_state_dict(trainer["optimizer"])
        iteration, env_steps = int(trainer["iteration"]), int(trainer["env_steps"])
        adaptive_coef = float(trainer.get("anchor_coef", adaptive_coef))
        ranks = trainer["ranks"]
        if len(ranks) != dist.world:
            raise InputError(f"{out}: the run was made with {len(ranks)} processes, not {dist.world}")
        mine = ranks[dist.rank]
        env.load_state_dict(mine["env"])
        if scale is not None:
            scale.load_state_dict(mine["scale"])
        set_rng_states(mine["rng"], device)
        if dist.main:
            for name in ("iterations.csv", "validation.csv"):
                truncate_csv(out / name, iteration, "iteration")
    if dist.main and not control.resume:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "config.json", {
            "fingerprint": key, "policy": "ppo", "config": cfg.to_dict(), "store": str(store),
            "store_manifest_sha256": store_hash(store), "split": control.split,
            "subset": str(control.subset) if control.subset else None, "scenarios": len(ids),
            "init": str(control.init), "init_config": {k: init_cfg.get(k) for k in ("fingerprint", "run", "step")},
            "world_size": dist.world, "memory": memory, "distill": distill, "code_version": code_version(),
            "layout": layout.to_dict(), "sim": cfg.sim_config().to_dict(),
        })  # fmt: skip
    board = Board(out, dist.main)
    protocol = Protocol.END_AT_ARRIVAL if cfg.end_on_arrival else Protocol.FULL_EPISODE
    train_metrics = metrics(protocol)
    best_metric = primary(cfg.val_protocol).name

    def validate_now() -> dict:  # closed-loop validation through the evaluator, outside the training RNG
        rng = rng_states(device)
        val = validate(model, layout, store, cfg.val_split, cfg.val_limit, cfg.val_agents, cfg.val_idm,
                       cfg.val_protocol, device, "ppo", Path(cfg.val_subset) if cfg.val_subset else None)  # fmt: skip
        set_rng_states(rng, device)
        return val

    # the rollout buffer: one row per step of every slot
    t_steps, d, n_tok = cfg.rollout_steps, cfg.dynamics.action_dim, layout.num_tokens
    buf_values = torch.zeros(t_steps, envs, n_tok, TOKEN_WIDTH, device=device)
    buf_mask = torch.zeros(t_steps, envs, n_tok, dtype=torch.bool, device=device)
    buf_unit = torch.zeros(t_steps, envs, d, device=device)
    buf_logp, buf_value, buf_reward, buf_done = (torch.zeros(t_steps, envs, device=device) for _ in range(4))
    if dist.main and cfg.val_every and iteration == 0:  # where PPO starts from, for the curves and RUN/best
        val = validate_now()
        truncate_csv(out / "validation.csv", -1, "iteration")
        append_csv(out / "validation.csv", [{"iteration": 0, "env_steps": 0, **val}])
        info = {"policy": "ppo", "iteration": 0, "env_steps": 0, "run": str(out), "fingerprint": key}
        save_checkpoint(out / "best", model, layout, {**info, "validation": val})
    dist.barrier()
    start = time.perf_counter()
    iterations_this_run, stopped = 0, False
    while iteration < cfg.iterations:
        # -------------------------------------------------------------------- rollout
        t0 = time.perf_counter()
        model.eval()
        finished: list[dict[str, torch.Tensor]] = []
        with torch.no_grad():
            for k in range(t_steps):
                values, mask = env.observe()
                buf_values[k], buf_mask[k] = values, mask
                unit, logp, _, value = policy(values, mask)
                step = env.step(model.to_action(unit))
                reward = step.reward if scale is None else scale(step.reward, step.ended)
                if step.final_tokens is not None:  # bootstrap the time limit (and arrival) with V(final state)
                    _, _, _, v_final = policy(*step.final_tokens)
                    reward = reward.index_add(0, torch.nonzero(step.truncated, as_tuple=True)[0], cfg.gamma * v_final)
                if step.finished is not None:
                    finished.append(step.finished)
                buf_unit[k], buf_logp[k], buf_value[k] = unit, logp, value
                buf_reward[k], buf_done[k] = reward, step.ended.to(torch.float32)
            if not bool(torch.isfinite(buf_reward).all()):
                raise InputError(f"{out}: iteration {iteration}: non-finite reward; {_last_good(out)}")

            # ---------------------------------------------------------------- GAE
            _, _, _, next_value = policy(*env.observe())
            adv, returns = gae(buf_reward, buf_value, buf_done, next_value, cfg.gamma, cfg.gae_lambda)
        t_rollout = time.perf_counter() - t0

        # -------------------------------------------------------------------- update
        t1 = time.perf_counter()
        model.train()
        b = t_steps * envs
        f_values, f_mask = buf_values.view(b, n_tok, TOKEN_WIDTH), buf_mask.view(b, n_tok)
        f_unit, f_logp, f_adv = buf_unit.view(b, d), buf_logp.view(b), adv.view(b)
        f_ret, f_val = returns.view(b), buf_value.view(b)
        n_mb = math.ceil(b / cfg.minibatch_size)
        policy_on = 0.0 if iteration < cfg.value_warmup else 1.0
        anchor_coef = adaptive_coef if cfg.anchor_target is not None else cfg.anchor_weight(env_steps)
        stats = dict.fromkeys(STATS, 0.0)
        bc_sum = 0.0
        updates, kl_stop = 0, False
        for _epoch in range(cfg.epochs):
            perm = torch.randperm(b, device=device)
            for mb in perm.chunk(n_mb):
                _, new_logp, entropy, new_value, *kl = net(f_values[mb], f_mask[mb], f_unit[mb], anchor is not None)
                loss = ppo_loss(new_logp, f_logp[mb], f_adv[mb], new_value, f_val[mb], f_ret[mb], entropy,
                                clip=cfg.clip, clip_value=cfg.clip_value, norm_adv=cfg.norm_adv,
                                ent_coef=cfg.ent_coef, value_coef=cfg.value_coef, policy_on=policy_on,
                                anchor_kl=kl[0] if kl else None, anchor_coef=anchor_coef)  # fmt: skip
                total = loss.total
                if bc is not None:
                    bc_loss = bc.loss(model, iteration, updates, cfg.bc_batch_size)
                    total = total + policy_on * cfg.bc_coef * bc_loss
                    bc_sum += float(bc_loss.detach())
                    if not math.isfinite(bc_sum):
                        raise InputError(f"{out}: iteration {iteration}: non-finite BC loss; {_last_good(out)}")
                terms = loss.floats()
                for name in ("value", "entropy", "policy", "total"):
                    if not math.isfinite(terms[name]):  # the value first: non-finite values make the advantages so
                        raise InputError(f"{out}: iteration {iteration}: non-finite {name} loss; {_last_good(out)}")
                opt.zero_grad(set_to_none=True)
                total.backward()
                clip_gradients(clipped, cfg.max_grad_norm)
                opt.step()
                updates += 1
                for column, term in STATS.items():
                    stats[column] += terms[term]
                if cfg.target_kl is not None and terms["approx_kl"] > 1.5 * cfg.target_kl:  # SB3's early stop
                    kl_stop = True
                    break
            if kl_stop:
                break
        t_update = time.perf_counter() - t1
        if cfg.anchor_target is not None and policy_on and updates:
            adaptive_coef = adapt_anchor(adaptive_coef, stats["anchor_kl"] / updates, cfg.anchor_target)
        iteration += 1
        env_steps += b * dist.world
        iterations_this_run += 1

        # -------------------------------------------------------------------- logging
        var = f_ret.var()
        explained = float(1 - (f_ret - f_val).var() / var) if float(var) > 0 else float("nan")
        if finished:  # episodes, return sum, steps sum, metric sums (summed over ranks)
            flags = {k2: torch.cat([f[k2] for f in finished]) for k2 in finished[0]}
            sums = [flags["reward"].sum(), flags["steps"].to(torch.float32).sum()]
            sums += [flags[m.column].to(torch.float32).sum() for m in train_metrics]
            ep = torch.stack([torch.tensor(float(flags["reward"].numel()), device=device), *sums])
        else:
            ep = torch.zeros(3 + len(train_metrics), device=device)
        if dist.world > 1:
            torch.distributed.all_reduce(ep)
        n_ep = int(ep[0])
        row = {"iteration": iteration, "env_steps": env_steps, "episodes": n_ep,
               "return": round(float(ep[1]) / n_ep, 4) if n_ep else "",
               "episode_steps": round(float(ep[2]) / n_ep, 2) if n_ep else "",
               **{m.name: round(100 * float(ep[3 + i]) / n_ep, 3) if n_ep else "" for i, m in enumerate(train_metrics)},
               **{k2: round(v / max(updates, 1), 6) for k2, v in stats.items()},
               **({"bc_loss": round(bc_sum / max(updates, 1), 6)} if bc is not None else {}),
               **({"anchor_coef": round(anchor_coef, 6)} if cfg.anchor_target is not None else {}),
               "explained_variance": round(explained, 4), "updates": updates, "lr": cfg.lr,
               "reward_scale": round(float(scale.std), 6) if scale is not None else 1.0,
               "sps_rollout": round(b * dist.world / t_rollout, 1), "sps_update": round(b * dist.world / t_update, 1),
               "sps": round(b * dist.world / (t_rollout + t_update), 1)}  # fmt: skip
        over = control.max_minutes is not None and (time.perf_counter() - start) / 60 >= control.max_minutes
        over = over or (
            control.stop_after_iterations is not None and iterations_this_run >= control.stop_after_iterations
        )
        if dist.world > 1:
            flag = torch.tensor([float(over)], device=device)
            torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
            over = bool(flag.item())
        last_iteration = iteration >= cfg.iterations
        stopped = over and not last_iteration
        save = last_iteration or over or iteration % cfg.checkpoint_every == 0
        # every rank's trainer state (its envs, its stream, its RNG) goes into rank 0's checkpoint
        mine = {"env": env.state_dict(), "rng": rng_states(device)} if save else None
        if save and scale is not None:
            mine["scale"] = scale.state_dict()
        ranks = [mine]
        if save and dist.world > 1:
            ranks = [None] * dist.world
            torch.distributed.all_gather_object(ranks, mine)
        if dist.main:
            append_csv(out / "iterations.csv", [row])
            board.log(row, env_steps, "train")
            if progress:
                ret = f"{row['return']:.2f}" if n_ep else "-"
                progress(f"train ppo ({cfg.preset}) return {ret}", min(env_steps, cfg.total_steps), cfg.total_steps)
            val = None
            if cfg.val_every and (iteration % cfg.val_every == 0 or last_iteration):
                val = validate_now()
                vrow = {"iteration": iteration, "env_steps": env_steps, **val}
                append_csv(out / "validation.csv", [vrow])
                board.log(vrow, env_steps, "validation")
            info = {"policy": "ppo", "iteration": iteration, "env_steps": env_steps, "run": str(out),
                    "fingerprint": key}  # fmt: skip
            # RUN/best before RUN/checkpoint: a run killed between the two redoes this iteration on
            # --resume (the same validation, the same RUN/best), never skips its RUN/best
            if val is not None and val[best_metric] > best_validation(out, best_metric):
                save_checkpoint(out / "best", model, layout, {**info, "validation": val})
            if save:
                trainer = {"optimizer": opt.state_dict(), "iteration": iteration, "env_steps": env_steps,
                           "anchor_coef": adaptive_coef,
                           "ranks": ranks, "critic": policy.critic_state()}  # fmt: skip
                save_checkpoint(out / "checkpoint", model, layout, info, trainer)
            if save:
                plot_ppo_curves(out)
        dist.barrier()
        if over:
            break
    summary = {"iterations": iteration, "env_steps": env_steps, "seconds": round(time.perf_counter() - start, 2),
               "stopped_early": stopped}  # fmt: skip
    return finish_run(out, dist, policy, summary)


def report(out: Path, summary: dict) -> str:
    return report_line(out, f"{summary['iterations']} iterations, {summary['env_steps']} env-steps", summary)
