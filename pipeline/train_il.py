"""`ecd train il`: behaviour cloning of the EasyChauffeur planner on tokenised shards.

Loss (SPEC §5): weighted L1 between predicted and expert actions, w = (1, 5) for bicycle (a, κ)
and (1, 50, 50) for waypoints (Δx, Δy, Δyaw); Adam, lr 1e-4, no decay, 5 epochs, 3,000 samples
per optimiser step per process (ecd's reading of "scenarios per batch 500, batch size 6").
By default the weights apply to actions normalised to [-1, 1] by their ranges (Waymax's
`normalize_actions`; ecd's reading, docs/model.md): in raw units w_κ/w_a = 5·6/0.3 = 100, where
raw units (1, 5) leave the curvature unlearnt. `loss_units="raw"` weights the raw actions.

Runs on one process or many (`torchrun`, DistributedDataParallel; gloo on CPU, nccl on CUDA):
every epoch draws one seeded permutation of the samples, each rank takes every world-th sample
of it (the same number on every rank), and gradients are averaged. Rank 0 writes:

    RUN/config.json              resolved configuration, data manifest, code version
    RUN/losses.csv               epoch, step, samples seen, lr, loss and per-dimension L1
    RUN/validation.csv           epoch, step, AR, OR, CR, PR of closed-loop validation
    RUN/curves.png               training loss and validation AR
    RUN/checkpoint/              the latest checkpoint (atomic; `ecd eval --planners RUN/checkpoint`)
    RUN/best/                    the checkpoint with the best closed-loop validation AR so far
    RUN/ranks/rank-K.json        each rank's final weight digest (identical across ranks)

`--resume` continues from RUN/checkpoint with the same configuration (a changed one is refused),
from the optimiser step where the run stopped, with the RNG states saved there: an interrupted and
resumed run ends with the same weights as an uninterrupted one. How long one invocation runs
(`max_minutes`, `stop_after_steps`) is not part of the configuration.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch
from torch import nn

from model.checkpoint import load_model, load_trainer, recover_checkpoint, save_checkpoint
from model.network import EasyChauffeur, compact
from pipeline.episodes.episode_runner import validate
from pipeline.store.loader import store_hash
from pipeline.tokens.shards import default_token_dir, load_shards, read_manifest, write_tokens
from pipeline.tokens.stream import StreamPlan, TokenStream
from pipeline.training.il_config import ILConfig, RunControl
from pipeline.training.il_loss import weighted_l1
from pipeline.util.atomic import write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.stage_choices import DataMode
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
from pipeline.viz.training_curves import plot_il_curves
from sim.protocol import primary


def lr_at(cfg: ILConfig, step: int, total_steps: int) -> float:
    """Learning rate of optimiser step `step` (0-based) of `total_steps`: linear warm-up, then
    constant (the paper) or cosine decay to 0 at the last step. A pure function of the step, so a
    resumed run continues the same schedule."""
    warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
    if cfg.lr_schedule == "constant":
        return cfg.lr * warm
    frac = min(1.0, step / max(1, total_steps - 1))
    return cfg.lr * warm * 0.5 * (1.0 + math.cos(math.pi * frac))


def _epoch_batches(data, plan: StreamPlan | None, cfg: ILConfig, dist, epoch: int, first: int, tokens_dir: Path,
                   layout):  # fmt: skip
    """(tokens, mask, action) batches of this rank for steps first.. of `epoch`.

    memory: one seeded permutation of all samples per epoch, rank r takes every world-th of it.
    stream: the rank's own shards through the shuffle buffer (pipeline/tokens/stream.py)."""
    if plan is not None:
        stream = TokenStream(tokens_dir, plan, layout.num_tokens, dist.rank, epoch, cfg.buffer_samples)
        yield from stream.batches(skip=first)
        return
    m = data.tokens.shape[0]
    per_rank = m // dist.world
    g = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
    perm = torch.randperm(m, generator=g)[: per_rank * dist.world]
    mine = perm[dist.rank :: dist.world]
    for k in range(first, math.ceil(per_rank / cfg.batch_size)):
        idx = mine[k * cfg.batch_size : (k + 1) * cfg.batch_size]
        yield data.tokens[idx], data.mask[idx], data.action[idx]


def run(cfg: ILConfig, control: RunControl, progress: Progress | None = None) -> dict:
    """Train; returns the final summary (also RUN/summary.json). Tokenises `split` (or the
    subset) into the token directory first when it holds no shards yet."""
    store, out, resume, subset = control.store, Path(control.out), control.resume, control.subset
    tokens_dir = control.tokens or default_token_dir(store, control.split, cfg.dynamics, subset, cfg.ego_token,
                                                     control.replays, control.layout)  # fmt: skip
    dist = init_distributed(control.device)
    if dist.main and not (Path(tokens_dir) / "manifest.json").is_file():  # reported: a big split takes minutes
        write_tokens(store, control.split, cfg.dynamics, subset, tokens_dir, ego_token=cfg.ego_token, progress=progress,
                     replays=control.replays, layout_name=control.layout)  # fmt: skip
    dist.barrier()
    manifest = read_manifest(tokens_dir)
    if subset is not None and manifest.get("subset") != str(Path(subset).resolve()):
        raise InputError(f"{tokens_dir}: tokens were made for subset {manifest.get('subset')}, not {subset}")
    if manifest["dynamics"] != cfg.dynamics:
        raise InputError(f"{tokens_dir}: tokens carry {manifest['dynamics']} actions, the model is {cfg.dynamics}")
    layout = manifest["layout"]
    if layout.name != control.layout:
        raise InputError(f"{tokens_dir}: tokens in the {layout.name} layout, not --layout {control.layout}")
    if layout.ego != cfg.ego_token:
        raise InputError(f"{tokens_dir}: tokens {'with' if layout.ego else 'without'} the ego token do not match --"
                         f"{'' if cfg.ego_token else 'no-'}ego-token")  # fmt: skip
    key = fingerprint({"config": cfg.to_dict(), "tokens": manifest["fingerprint"], "store": store_hash(store)})
    cfg_path = out / "config.json"
    claim_output_dir(out, "config.json", key, "a training run", resume=resume, take_lock=dist.main)
    if resume and dist.main:  # a run killed while saving: its last good checkpoint back in place
        for name in ("checkpoint", "best"):
            recover_checkpoint(out / name)
    dist.barrier()
    if resume and not (out / "checkpoint" / "trainer.pt").is_file():
        # Stopped before its first checkpoint (killed, a full disk): nothing to continue, so the same run
        # starts over (its logs held only rows of the lost steps), as PPO's does.
        resume = False
        if dist.main:
            for name in ("losses.csv", "validation.csv"):
                (out / name).unlink(missing_ok=True)
    dist.barrier()

    plan: StreamPlan | None = None
    data = None
    if cfg.data is DataMode.STREAM:
        plan = StreamPlan(tuple(manifest["shards"]), tuple(manifest["rows"]), dist.world, cfg.batch_size, cfg.seed)
        if plan.steps(0) < 1:
            raise InputError(f"{tokens_dir}: the smallest rank's shards hold fewer rows than one batch "
                             f"({cfg.batch_size}); lower --batch-size or use fewer processes")  # fmt: skip
    else:
        data = load_shards(tokens_dir)
        if data.tokens.shape[0] < dist.world:
            raise InputError(f"{tokens_dir}: {data.tokens.shape[0]} samples are too few for {dist.world} processes")
    torch.manual_seed(cfg.seed)
    model = EasyChauffeur(cfg.preset, cfg.dynamics, cfg.dropout).to(dist.device)
    for head in (model.policy_head, model.value_head):  # PPO heads: not trained by IL
        head.requires_grad_(False)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    epoch0, step0_in_epoch, step, samples = 0, 0, 0, 0
    if resume:
        loaded, _, _ = load_model(out / "checkpoint")
        model.load_state_dict(loaded.state_dict())
        trainer = load_trainer(out / "checkpoint")
        opt.load_state_dict(trainer["optimizer"])
        epoch0, step, samples = int(trainer["epoch"]), int(trainer["step"]), int(trainer["samples"])
        step0_in_epoch = int(trainer.get("epoch_step", 0))
        set_rng_states(trainer.get("rng"), dist.device)
        if dist.main:  # rows written after that checkpoint (a kill during validation) are done again
            for name in ("losses.csv", "validation.csv"):
                truncate_csv(out / name, step)
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        if not resume:
            write_json_atomic(cfg_path, {
                "fingerprint": key, "policy": "il", "config": cfg.to_dict(), "store": str(store),
                "tokens": str(tokens_dir), "token_manifest": {k: manifest[k] for k in ("fingerprint", "split", "subset",
                "scenarios", "total_rows", "store_manifest_sha256")}, "world_size": dist.world,
                "code_version": code_version(), "layout": layout.to_dict(),
            })  # fmt: skip
    net = nn.parallel.DistributedDataParallel(model) if dist.world > 1 else model
    weights = torch.tensor(cfg.raw_loss_weights, device=dist.device)
    if plan is None:
        epoch_steps = [math.ceil(data.tokens.shape[0] // dist.world / cfg.batch_size)] * cfg.epochs
    else:
        epoch_steps = [plan.steps(e) for e in range(cfg.epochs)]
    total_steps = sum(epoch_steps)
    start = time.perf_counter()
    stopped = False
    done_epochs = epoch0
    steps_this_run = 0
    for epoch in range(epoch0, cfg.epochs):
        steps_per_epoch = epoch_steps[epoch]
        model.train()
        rows = []
        first = step0_in_epoch if epoch == epoch0 else 0
        k = first
        batches = _epoch_batches(data, plan, cfg, dist, epoch, first, tokens_dir, layout)
        for k, (batch_tokens, batch_mask, batch_action) in enumerate(batches, start=first):
            values, mask = compact(batch_tokens, batch_mask, layout)
            pred = net(values.to(dist.device), mask.to(dist.device))
            loss, per_dim = weighted_l1(pred, batch_action.to(dist.device), weights)
            lr = lr_at(cfg, step, total_steps)
            for group in opt.param_groups:
                group["lr"] = lr
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            samples += len(batch_action) * dist.world
            loss_value = float(loss.detach())  # one device sync per step
            rows.append({"epoch": epoch, "step": step, "samples": samples, "lr": lr, "loss": loss_value,
                         **{f"l1_{i}": float(v) for i, v in enumerate(per_dim)}})  # fmt: skip
            steps_this_run += 1
            if progress and dist.main:
                progress(f"train il-{cfg.dynamics} ({cfg.preset}) loss {loss_value:.4f}", step, total_steps)
            if control.stop_after_steps is not None and steps_this_run >= control.stop_after_steps:
                stopped = k + 1 < steps_per_epoch or epoch + 1 < cfg.epochs
                if stopped:
                    break
            if control.max_minutes is not None:
                over = torch.tensor([float((time.perf_counter() - start) / 60 >= control.max_minutes)])
                if dist.world > 1:  # every rank stops at the same step
                    torch.distributed.all_reduce(over, op=torch.distributed.ReduceOp.MAX)
                if over.item() > 0:
                    stopped = True
                    break
        epoch_done = not stopped or k + 1 == steps_per_epoch
        done_epochs = epoch + 1 if epoch_done else epoch
        if dist.main:
            append_csv(out / "losses.csv", rows)
            val = None
            every = max(cfg.val_every, 1)
            due = bool(cfg.val_every) and epoch_done and (done_epochs % every == 0 or done_epochs == cfg.epochs)
            if due or (cfg.val_every and stopped):
                rng = rng_states(dist.device)  # validation draws nothing, but keep training's streams exact
                val = validate(model, layout, store, cfg.val_split, cfg.val_limit, cfg.val_agents, cfg.val_idm,
                               cfg.val_protocol, dist.device, "il")  # fmt: skip
                set_rng_states(rng, dist.device)
                append_csv(out / "validation.csv", [{"epoch": epoch, "step": step, "samples": samples, **val}])
            trainer = {"optimizer": opt.state_dict(), "epoch": done_epochs, "epoch_step": 0 if epoch_done else k + 1,
                       "step": step, "samples": samples, "rng": rng_states(dist.device)}  # fmt: skip
            info = {"policy": "il", "epoch": done_epochs, "step": step, "samples": samples, "run": str(out),
                    "fingerprint": key}  # fmt: skip
            best = primary(cfg.val_protocol).name
            if val is not None and val[best] > best_validation(out, best):  # the best validation AR so far
                save_checkpoint(out / "best", model, layout, {**info, "validation": val})
            # last: a run killed before it redoes this epoch's end, best included (tests/test_ppo_resume.py's rule)
            save_checkpoint(out / "checkpoint", model, layout, info, trainer)
            plot_il_curves(out)
        dist.barrier()
        if stopped:
            break
    seconds = round(time.perf_counter() - start, 2)
    summary = {"epochs": done_epochs, "steps": step, "samples": samples, "seconds": seconds, "stopped_early": stopped}
    return finish_run(out, dist, model, summary)


def report(out: Path, summary: dict) -> str:
    return report_line(out, f"{summary['steps']} steps, {summary['samples']} samples", summary)
