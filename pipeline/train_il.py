"""`ecd train il`: behaviour cloning of the EasyChauffeur planner on tokenised shards.

Loss (SPEC §5): weighted L1 between predicted and expert actions, w = (1, 5) for bicycle (a, κ)
and (1, 50, 50) for waypoints (Δx, Δy, Δyaw); Adam, lr 1e-4, no decay, 5 epochs, 3,000 samples
per optimiser step per process (ecd's reading of "scenarios per batch 500, batch size 6").
By default the weights apply to actions normalised to [-1, 1] by their ranges (Waymax's
`normalize_actions`; ecd's reading, docs/model.md): in raw units w_κ/w_a = 5·6/0.3 = 100, where
raw units (1, 5) leave the curvature unlearnt. `loss_units="raw"` weights the raw actions.

`run` is a loop over named steps, as train_ppo.py's: `open_run_folder` (the tokens, made when
missing; the fingerprint; the claimed folder), `build_learner` (the data, the model, Adam),
`start` or `resume`, then per epoch `train_epoch` and `save_and_validate`.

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
from dataclasses import dataclass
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


@dataclass(frozen=True)
class RunFolder:
    """What the set-up settled: the processes, the tokens (and their manifest), the fingerprint,
    whether the run resumes (False when a resumed run had no checkpoint yet: it starts over)."""

    control: RunControl
    dist: Dist
    tokens_dir: Path
    manifest: dict
    key: str
    resume: bool

    @property
    def out(self) -> Path:
        return Path(self.control.out)


@dataclass
class Learner:
    """The model, its optimiser and the data, with the steps of each epoch."""

    model: nn.Module
    net: nn.Module  # the model, wrapped in DDP on several processes (once its weights are loaded: `run`)
    opt: torch.optim.Optimizer
    data: object | None  # memory: every sample (pipeline/tokens/shards.py load_shards)
    plan: StreamPlan | None  # stream: the shards' plan
    epoch_steps: list[int]  # optimiser steps per epoch on each rank
    weights: torch.Tensor  # the L1 weights per raw action dimension


@dataclass
class Clock:
    """Where training stands (a checkpoint's trainer state holds it)."""

    epoch: int = 0  # epochs finished
    epoch_step: int = 0  # steps done in the unfinished epoch
    step: int = 0
    samples: int = 0
    this_run: int = 0  # steps of this invocation
    start: float = 0.0


def run(cfg: ILConfig, control: RunControl, progress: Progress | None = None) -> dict:
    """Train; returns the final summary (also RUN/summary.json). Tokenises `split` (or the
    subset) into the token directory first when it holds no shards yet."""
    folder = open_run_folder(cfg, control, progress)
    learner = build_learner(cfg, folder)
    clock = resume(cfg, folder, learner) if folder.resume else start(cfg, folder)
    if folder.dist.world > 1:
        learner.net = nn.parallel.DistributedDataParallel(learner.model)
    total_steps = sum(learner.epoch_steps)
    clock.start, stopped = time.perf_counter(), False
    for epoch in range(clock.epoch, cfg.epochs):
        rows, stopped, epoch_done = train_epoch(cfg, folder, learner, clock, epoch, total_steps, progress)
        clock.epoch = epoch + 1 if epoch_done else epoch
        if folder.dist.main:
            save_and_validate(cfg, folder, learner, clock, epoch, rows, epoch_done, stopped)
        folder.dist.barrier()
        if stopped:
            break
    seconds = round(time.perf_counter() - clock.start, 2)
    summary = {"epochs": clock.epoch, "steps": clock.step, "samples": clock.samples, "seconds": seconds,
               "stopped_early": stopped}  # fmt: skip
    return finish_run(folder.out, folder.dist, learner.model, summary)


def open_run_folder(cfg: ILConfig, control: RunControl, progress: Progress | None) -> RunFolder:
    """The tokens (made when missing, checked against the configuration), the fingerprint and the
    claimed run folder (a resumed run's half-written checkpoint put back)."""
    store, out, resume_run, subset = control.store, Path(control.out), control.resume, control.subset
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
    claim_output_dir(out, "config.json", key, "a training run", resume=resume_run, take_lock=dist.main)
    if resume_run and dist.main:  # a run killed while saving: its last good checkpoint back in place
        for name in ("checkpoint", "best"):
            recover_checkpoint(out / name)
    dist.barrier()
    if resume_run and not (out / "checkpoint" / "trainer.pt").is_file():
        # Stopped before its first checkpoint (killed, a full disk): nothing to continue, so the same run
        # starts over (its logs held only rows of the lost steps), as PPO's does.
        resume_run = False
        if dist.main:
            for name in ("losses.csv", "validation.csv"):
                (out / name).unlink(missing_ok=True)
    dist.barrier()
    return RunFolder(control, dist, Path(tokens_dir), manifest, key, resume_run)


def build_learner(cfg: ILConfig, folder: RunFolder) -> Learner:
    """The data (in memory or streamed), the seeded model (its PPO heads frozen) and Adam."""
    dist, tokens_dir, manifest = folder.dist, folder.tokens_dir, folder.manifest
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
    weights = torch.tensor(cfg.raw_loss_weights, device=dist.device)
    if plan is None:
        epoch_steps = [math.ceil(data.tokens.shape[0] // dist.world / cfg.batch_size)] * cfg.epochs
    else:
        epoch_steps = [plan.steps(e) for e in range(cfg.epochs)]
    return Learner(model, model, opt, data, plan, epoch_steps, weights)


def resume(cfg: ILConfig, folder: RunFolder, learner: Learner) -> Clock:
    """RUN/checkpoint back: weights, optimiser, the clock and the RNG states; the logs cut back to
    its step."""
    out, dist = folder.out, folder.dist
    loaded, _, _ = load_model(out / "checkpoint")
    learner.model.load_state_dict(loaded.state_dict())
    trainer = load_trainer(out / "checkpoint")
    learner.opt.load_state_dict(trainer["optimizer"])
    clock = Clock(int(trainer["epoch"]), int(trainer.get("epoch_step", 0)), int(trainer["step"]),
                  int(trainer["samples"]))  # fmt: skip
    set_rng_states(trainer.get("rng"), dist.device)
    if dist.main:  # rows written after that checkpoint (a kill during validation) are done again
        for name in ("losses.csv", "validation.csv"):
            truncate_csv(out / name, clock.step)
    return clock


def start(cfg: ILConfig, folder: RunFolder) -> Clock:
    """A new run: its record RUN/config.json (rank 0)."""
    out, dist, manifest = folder.out, folder.dist, folder.manifest
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "config.json", {
            "fingerprint": folder.key, "policy": "il", "config": cfg.to_dict(), "store": str(folder.control.store),
            "tokens": str(folder.tokens_dir), "token_manifest": {k: manifest[k] for k in ("fingerprint", "split",
            "subset", "scenarios", "total_rows", "store_manifest_sha256")}, "world_size": dist.world,
            "code_version": code_version(), "layout": manifest["layout"].to_dict(),
        })  # fmt: skip
    return Clock()


def train_epoch(cfg: ILConfig, folder: RunFolder, learner: Learner, clock: Clock, epoch: int, total_steps: int,
                progress: Progress | None) -> tuple[list[dict], bool, bool]:  # fmt: skip
    """The optimiser steps of one epoch (from where a resumed run stopped in it) until it ends or
    this invocation's time or steps are up: (the losses' rows, stopped, the epoch finished)."""
    dist, control, layout = folder.dist, folder.control, folder.manifest["layout"]
    steps_per_epoch = learner.epoch_steps[epoch]
    learner.model.train()
    rows, stopped = [], False
    first = clock.epoch_step if epoch == clock.epoch else 0
    k = first
    batches = _epoch_batches(learner.data, learner.plan, cfg, dist, epoch, first, folder.tokens_dir, layout)
    for k, (batch_tokens, batch_mask, batch_action) in enumerate(batches, start=first):
        values, mask = compact(batch_tokens, batch_mask, layout)
        pred = learner.net(values.to(dist.device), mask.to(dist.device))
        loss, per_dim = weighted_l1(pred, batch_action.to(dist.device), learner.weights)
        lr = lr_at(cfg, clock.step, total_steps)
        for group in learner.opt.param_groups:
            group["lr"] = lr
        learner.opt.zero_grad(set_to_none=True)
        loss.backward()
        learner.opt.step()
        clock.step += 1
        clock.samples += len(batch_action) * dist.world
        loss_value = float(loss.detach())  # one device sync per step
        rows.append({"epoch": epoch, "step": clock.step, "samples": clock.samples, "lr": lr, "loss": loss_value,
                     **{f"l1_{i}": float(v) for i, v in enumerate(per_dim)}})  # fmt: skip
        clock.this_run += 1
        if progress and dist.main:
            progress(f"train il-{cfg.dynamics} ({cfg.preset}) loss {loss_value:.4f}", clock.step, total_steps)
        if control.stop_after_steps is not None and clock.this_run >= control.stop_after_steps:
            stopped = k + 1 < steps_per_epoch or epoch + 1 < cfg.epochs
            if stopped:
                break
        if control.max_minutes is not None:
            over = torch.tensor([float((time.perf_counter() - clock.start) / 60 >= control.max_minutes)])
            if dist.world > 1:  # every rank stops at the same step
                torch.distributed.all_reduce(over, op=torch.distributed.ReduceOp.MAX)
            if over.item() > 0:
                stopped = True
                break
    clock.epoch_step = 0 if (not stopped or k + 1 == steps_per_epoch) else k + 1
    return rows, stopped, not stopped or k + 1 == steps_per_epoch


def save_and_validate(cfg: ILConfig, folder: RunFolder, learner: Learner, clock: Clock, epoch: int, rows: list[dict],
                      epoch_done: bool, stopped: bool) -> None:  # fmt: skip
    """Rank 0 at an epoch's end (or a stop): the losses' rows, the validation when due (and RUN/best
    when it improves), the checkpoint, the curves."""
    out, dist, layout = folder.out, folder.dist, folder.manifest["layout"]
    append_csv(out / "losses.csv", rows)
    val = None
    every = max(cfg.val_every, 1)
    due = bool(cfg.val_every) and epoch_done and (clock.epoch % every == 0 or clock.epoch == cfg.epochs)
    if due or (cfg.val_every and stopped):
        val = validate(learner.model, layout, folder.control.store, cfg.val_split, cfg.val_limit, cfg.val_agents,
                       cfg.val_idm, cfg.val_protocol, dist.device, "il")  # fmt: skip
        append_csv(out / "validation.csv", [{"epoch": epoch, "step": clock.step, "samples": clock.samples, **val}])
    trainer = {"optimizer": learner.opt.state_dict(), "epoch": clock.epoch, "epoch_step": clock.epoch_step,
               "step": clock.step, "samples": clock.samples, "rng": rng_states(dist.device)}  # fmt: skip
    info = {"policy": "il", "epoch": clock.epoch, "step": clock.step, "samples": clock.samples, "run": str(out),
            "fingerprint": folder.key}  # fmt: skip
    best = primary(cfg.val_protocol).name
    if val is not None and val[best] > best_validation(out, best):  # the best validation AR so far
        save_checkpoint(out / "best", learner.model, layout, {**info, "validation": val})
    # last: a run killed before it redoes this epoch's end, best included (tests/test_ppo_resume.py's rule)
    save_checkpoint(out / "checkpoint", learner.model, layout, info, trainer)
    plot_il_curves(out)


def report(out: Path, summary: dict) -> str:
    return report_line(out, f"{summary['steps']} steps, {summary['samples']} samples", summary)
