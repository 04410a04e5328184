"""`ecd train --policy ppo`: PPO with a Beta policy in the batched simulator (EasyChauffeur-PPO).

The algorithm, top to bottom (cleanrl's layout; SPEC §4, §5):

1. Start from an IL checkpoint: its encoder and token layout, and (`beta_param` il-mean, the
   default) its IL head as the Beta policy's mean, so PPO starts where IL is; or a fresh (or
   distilled, `init_heads`) policy head (alpha-beta: the paper). The value has its own copy of
   the encoder (`critic`). Dropout is off throughout (a PPO ratio needs the same network at
   rollout and update). docs/ppo.md gives the reasons for every default.
2. The K training scenarios of the subset manifest become a `ScenarioBank` (sim/bank.py). N
   environment slots run in one batched `Simulator`; a slot whose episode ends draws its next
   scenario from the K (a seeded stream of shuffled passes over them) and restarts alone.
3. Rollout: `rollout_steps` steps of every slot. Per step: tokens of the N states, the encoder
   passes, Beta(α, β) per action dimension on [0, 1] (model/network.py BETA_PARAMS), a sample
   mapped to the action bounds, a simulator step, the reward of SPEC §2 (sim/config.py).
   An episode ends at t = 90 (a time limit: truncation), at the first collision or offroad when
   `end_on_collision`/`end_on_offroad` (terminal), or at arrival when `end_on_arrival` (treated
   as a truncation: arriving is not an MDP terminal, the world goes on). A truncated episode's
   last reward gets γ·V(its final state) added (the value bootstrap), then the slot resets.
4. GAE(γ, λ) over the rollout, the value of the state after the rollout bootstrapping the rest.
5. Update: `epochs` passes over the N·rollout_steps samples in minibatches of at most
   `minibatch_size`: clipped surrogate, value loss (optionally clipped), entropy bonus,
   loss = L_pg + ent_coef·(−entropy) + value_coef·L_value (the paper's table gives
   w_ent, w_value = 1, 0.01; SPEC §5), global gradient-norm clipping, Adam (the policy's mean at
   lr, the critic at value_lr, il-mean's spread at spread_lr); an optional target-KL stop. The
   first `value_warmup` iterations train the value only.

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
    RUN/validation.csv        closed-loop validation through the evaluator every val_every iterations
    RUN/curves.png            return, training and validation AR against env-steps
    RUN/checkpoint/           the latest checkpoint (atomic; `ecd eval --planner RUN/checkpoint`)
    RUN/best/                 the checkpoint with the best validation AR so far
    RUN/tensorboard/          the same scalars, when TensorBoard is installed

`--resume` continues RUN/checkpoint bit for bit: weights, optimiser, every RNG stream (torch's, the
scenario stream's) and the in-flight episodes (each slot's scenario and simulator state) are in
its trainer state.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import torch
from torch import nn

from model.checkpoint import load_model, load_trainer, read_config, save_checkpoint
from model.network import EasyChauffeur, compact
from model.tokens import TokenLayout, observe
from pipeline.episodes.run import validate
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.store.subset import subset_ids
from pipeline.training.ppo_config import PPOConfig, PPOControl
from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.choices import Critic, HeadInit
from pipeline.util.errors import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import code_version, fingerprint
from pipeline.util.training import (
    append_csv,
    arrival_key,
    best_validation,
    init_distributed,
    read_rows,
    rng_states,
    set_rng_states,
    truncate_csv,
    weight_digest,
)
from sim.bank import ScenarioBank
from sim.choices import Protocol
from sim.env import SimState, Simulator
from sim.protocol import metrics, primary
from sim.rollout import episode_flags

UNIT_EPS = 1e-6  # Beta samples are kept inside [eps, 1 - eps] (the density may diverge at 0 and 1)


# --------------------------------------------------------------------------- scenario stream


class ScenarioStream:
    """Which of the K bank scenarios a slot plays next: shuffled passes over all K, seeded."""

    def __init__(self, k: int, seed: int) -> None:
        self.k = k
        self.generator = torch.Generator().manual_seed(seed)
        self.order = torch.randperm(k, generator=self.generator)
        self.pos = 0

    def next(self, m: int) -> torch.Tensor:
        out = []
        while m > 0:
            if self.pos == self.k:
                self.order, self.pos = torch.randperm(self.k, generator=self.generator), 0
            take = min(m, self.k - self.pos)
            out.append(self.order[self.pos : self.pos + take])
            self.pos, m = self.pos + take, m - take
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.long)

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state(), "order": self.order, "pos": torch.tensor(self.pos)}

    def load_state_dict(self, d: dict) -> None:
        self.generator.set_state(d["generator"])
        self.order, self.pos = d["order"], int(d["pos"])


# --------------------------------------------------------------------------- environment slots


@dataclass(frozen=True)
class EnvStep:
    """One step of every slot, each (N,) unless noted."""

    reward: torch.Tensor  # float32
    ended: torch.Tensor  # bool: the episode ended at this step (the slot has restarted since)
    truncated: torch.Tensor  # bool: it ended by the time limit or arrival (bootstrap), not a terminal
    final_tokens: tuple[torch.Tensor, torch.Tensor] | None  # (values, mask) of the truncated slots' final states
    finished: dict[str, torch.Tensor] | None  # episode_flags of the ended slots (M,)


class TrainingEnvs:
    """N slots of a ScenarioBank: step them all, restart the ones whose episode ended on their next
    scenario from the stream (a gather and reset of those M slots only)."""

    def __init__(self, bank: ScenarioBank, envs: int, seed: int, cfg: PPOConfig, layout: TokenLayout) -> None:
        self.bank, self.cfg, self.layout = bank, cfg, layout
        self.stream = ScenarioStream(bank.size, seed)
        self.slot_scenario = self.stream.next(envs).to(bank.source.bidx.device)  # (N,) bank index per slot
        self.sim = bank.simulator(self.slot_scenario)
        self.state = self.sim.reset()

    def observe(self) -> tuple[torch.Tensor, torch.Tensor]:
        return _observe(self.sim, self.state, self.layout)

    def step(self, action: torch.Tensor) -> EnvStep:
        state, out = self.sim.step(self.state, action)
        ended = out.ended
        truncated = ended & ~terminal_end(state, self.cfg)
        reward = out.reward.to(torch.float32)
        final_tokens = finished = None
        if bool(ended.any()):  # one host sync per step
            slots = torch.nonzero(ended, as_tuple=True)[0]
            finished = {k: v[slots] for k, v in episode_flags(state).items()}
            trunc = torch.nonzero(truncated, as_tuple=True)[0]
            if trunc.numel():
                values, mask = _observe(self.sim, state, self.layout)
                final_tokens = (values[trunc], mask[trunc])
            nxt = self.stream.next(slots.numel()).to(slots.device)
            fresh = self.bank.assign(self.sim, slots, nxt).reset()
            self.slot_scenario = self.slot_scenario.index_copy(0, slots, nxt)
            state = tree_put(state, slots, fresh)
        self.state = state
        return EnvStep(reward, ended, truncated, final_tokens, finished)

    def state_dict(self) -> dict:
        return {"stream": self.stream.state_dict(), "slot_scenario": self.slot_scenario.cpu(),
                "state": tree_to_dict(self.state)}  # fmt: skip

    def load_state_dict(self, d: dict) -> None:
        self.stream.load_state_dict(d["stream"])
        self.slot_scenario = d["slot_scenario"].to(self.slot_scenario.device)
        self.sim = self.bank.simulator(self.slot_scenario)
        self.state = tree_from_dict(self.state, d["state"], device=self.slot_scenario.device)


# --------------------------------------------------------------------------- state trees


def tree_put(tree, slots: torch.Tensor, src):
    """A copy of `tree` whose rows `slots` (M,) are the rows of `src` (a tree of M rows)."""
    changes = {}
    for f in fields(tree):
        a, b = getattr(tree, f.name), getattr(src, f.name)
        changes[f.name] = a.index_copy(0, slots, b) if isinstance(a, torch.Tensor) else tree_put(a, slots, b)
    return replace(tree, **changes)


def tree_to_dict(tree, prefix: str = "") -> dict[str, torch.Tensor]:
    out = {}
    for f in fields(tree):
        v = getattr(tree, f.name)
        out.update({prefix + f.name: v.cpu()} if isinstance(v, torch.Tensor) else tree_to_dict(v, f"{prefix}{f.name}."))
    return out


def tree_from_dict(template, d: dict[str, torch.Tensor], prefix: str = "", device=None):
    changes = {}
    for f in fields(template):
        v = getattr(template, f.name)
        key = prefix + f.name
        changes[f.name] = d[key].to(device) if isinstance(v, torch.Tensor) else tree_from_dict(v, d, key + ".", device)
    return replace(template, **changes)


# --------------------------------------------------------------------------- returns


def terminal_end(state: SimState, cfg: PPOConfig) -> torch.Tensor:
    """(B,) bool: an episode that ended here ended in an MDP terminal (a collision or offroad that
    ends training episodes); every other end (t = 90, arrival) is a truncation to bootstrap."""
    return (state.collision & cfg.end_on_collision) | (state.offroad & cfg.end_on_offroad)


def gae(rewards, values, dones, next_value, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(advantages, returns), each (T, N), by GAE(γ, λ). rewards, values, dones (T, N): dones[k] = 1
    where the episode ended after step k (the next value is then another episode's; a truncated
    end's bootstrap is already in its reward); next_value (N,): the value after the last step."""
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for k in reversed(range(rewards.shape[0])):  # a loop over time steps only, batched over slots
        nv = next_value if k == rewards.shape[0] - 1 else values[k + 1]
        live = 1.0 - dones[k]
        delta = rewards[k] + gamma * nv * live - values[k]
        last = delta + gamma * lam * live * last
        adv[k] = last
    return adv, adv + values


# --------------------------------------------------------------------------- the policy


class ActorCritic(nn.Module):
    """The model's encoder + Beta policy, and the value, as one module (so DDP sees one forward).

    critic: `shared` (the value head on the policy's latent: the value loss trains the encoder too,
    SB3's default), `detached` (on the policy's latent without gradient into the encoder) or
    `separate` (the value head on its own encoder, a copy of the IL encoder: cleanrl's separate
    networks; the policy's encoder then only learns from the policy loss)."""

    def __init__(self, model: EasyChauffeur, critic: Critic = Critic.SEPARATE) -> None:
        super().__init__()
        self.model, self.critic = model, Critic(critic)
        self.critic_encoder = copy.deepcopy(model.encoder) if self.critic is Critic.SEPARATE else None

    def forward(self, values, mask, unit=None):
        """(unit action (B, d), log-prob (B,), entropy (B,), value (B,)); samples when unit is None."""
        latent = self.model.encoder(values, mask)
        dist = self.model.policy(latent)
        if unit is None:
            unit = dist.sample().clamp(UNIT_EPS, 1.0 - UNIT_EPS)
        if self.critic is Critic.SEPARATE:
            value_in = self.critic_encoder(values, mask)
        else:
            value_in = latent.detach() if self.critic is Critic.DETACHED else latent
        return unit, dist.log_prob(unit).sum(-1), dist.entropy().sum(-1), self.model.value(value_in)

    def critic_state(self) -> dict:
        """What the checkpoint's model.pt does not hold (the separate critic's encoder)."""
        return {} if self.critic_encoder is None else self.critic_encoder.state_dict()


def _observe(sim: Simulator, state: SimState, layout: TokenLayout):
    tok = observe(sim, state, layout)
    return tok.values, tok.mask


@torch.no_grad()
def distill_heads(model: EasyChauffeur, bank: ScenarioBank, layout: TokenLayout, cfg: PPOConfig, device) -> dict:
    """Fit the policy head to the IL head (encoder frozen): the Beta mean to the IL action
    (weighted L1 on normalised actions, IL's weights), log(α + β) to the log of the concentration
    whose standard deviation at the mean 0.5 is init_std (κ = 0.25 / std_unit² − 1).
    States: one deterministic IL episode of every bank scenario (at most num_envs of them)."""
    n = min(bank.size, cfg.num_envs)
    sim = bank.simulator(torch.arange(n))
    state = sim.reset()
    latents, targets = [], []
    for _ in range(sim.config.last_step - sim.config.first_step):
        if bool(state.done.all()):
            break
        values, mask = compact(*_observe(sim, state, layout), layout)
        latent = model.encoder(values, mask)
        action = model.il_head(latent) * model.action_scale
        keep = ~state.done
        latents.append(latent[keep])
        targets.append(model.to_unit(action.clamp(model.low, model.high))[keep])
        state, _ = sim.step(state, action)
    lat, tgt = torch.cat(latents), torch.cat(targets).clamp(UNIT_EPS, 1 - UNIT_EPS)
    weights = torch.tensor((1.0, 5.0), device=device) * 2.0  # IL's (1, 5) on [-1, 1] = 2x on [0, 1]
    std_unit = torch.tensor(cfg.init_std, device=device) / (model.high - model.low)
    log_conc = torch.log(0.25 / std_unit**2 - 1.0)  # (d,)
    opt = torch.optim.Adam(model.policy_head.parameters(), lr=1e-3)
    g = torch.Generator(device=lat.device).manual_seed(cfg.seed)
    loss_value = float("nan")
    with torch.enable_grad():
        for _ in range(cfg.distill_steps):
            idx = torch.randint(lat.shape[0], (min(1024, lat.shape[0]),), generator=g, device=lat.device)
            dist = model.policy(lat[idx])
            conc = dist.concentration1 + dist.concentration0
            fit = ((dist.mean - tgt[idx]).abs() * weights).sum(-1).mean()
            spread = ((conc.log() - log_conc) ** 2).mean()
            loss = fit + spread
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_value = float(loss.detach())
    dist = model.policy(lat)
    err = ((model.to_action(dist.mean) - model.to_action(tgt)).abs()).mean(0).tolist()
    return {"samples": int(lat.shape[0]), "loss": round(loss_value, 6), "mean_abs_error": [round(e, 6) for e in err]}


# --------------------------------------------------------------------------- set-up checks


def load_init(cfg: PPOConfig, init: Path, device) -> tuple[EasyChauffeur, TokenLayout, dict]:
    """The IL checkpoint's model, as a PPO model (dropout off, the Beta policy acting)."""
    config = read_config(init)
    if config["dynamics"] is not cfg.dynamics:
        raise InputError(f"{init}: the init checkpoint acts with {config['dynamics']} dynamics; PPO needs bicycle "
                         "(train IL with --dynamics bicycle)")  # fmt: skip
    if config["preset"] != cfg.preset:
        raise InputError(f"{init}: the init checkpoint is a {config['preset']!r} model; --preset {cfg.preset} "
                         f"expects a {cfg.preset!r} one")  # fmt: skip
    il, layout, _ = load_model(init, device)
    if not layout.ego:
        raise InputError(f"{init}: tokens without the ego token; the bicycle policy needs its speed")
    model = EasyChauffeur(cfg.preset, cfg.dynamics, 0.0, cfg.beta_offset, "policy", cfg.beta_param).to(device)
    model.load_state_dict(il.state_dict())
    if cfg.beta_param != "alpha-beta":
        model.init_spread(cfg.init_std)
    return model, layout, config


def _memory_check(bank: ScenarioBank, envs: int, cfg: PPOConfig, layout: TokenLayout, device) -> dict:
    """Bytes one slot needs (its simulator rows, its rollout buffer, activations) against what
    the device has free; refuses a --num-envs that cannot fit."""
    per_row = bank.bytes_per_scenario()
    tokens = layout.num_tokens
    buffer = cfg.rollout_steps * (tokens * 8 * 4 + 64)  # tokens, mask, actions, log-probs, values, rewards
    activations = tokens * 1024 * 4 * 6  # encoder activations of one observation (rollout forward)
    per_env = 2 * per_row + buffer + activations  # simulator rows, their state (about as large), buffer
    need = envs * per_env
    if device.type == "cuda":
        free = torch.cuda.mem_get_info(device)[0]
    else:
        free = None
        try:
            for line in Path("/proc/meminfo").read_text().splitlines():
                if line.startswith("MemAvailable:"):
                    free = int(line.split()[1]) * 1024
        except OSError:
            pass
    if free is not None and need > 0.9 * free:
        raise InputError(
            f"--num-envs {envs} needs about {need / 2**30:.1f} GiB ({per_env / 2**20:.2f} MiB per env) on "
            f"{device.type}, {free / 2**30:.1f} GiB is free; use at most {int(0.9 * free // per_env)} envs per process"
        )
    return {"bytes_per_env": int(per_env), "bytes_needed": int(need), "bytes_free": free}


# --------------------------------------------------------------------------- logging


def _plot(run: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, val = read_rows(run / "iterations.csv"), read_rows(run / "validation.csv")
    fig = Figure(figsize=(10, 3.4), constrained_layout=True)
    FigureCanvasAgg(fig)
    a, b = fig.subplots(1, 2)
    done = [r for r in rows if r["return"] != ""]
    if done:
        a.plot([int(r["env_steps"]) for r in done], [float(r["return"]) for r in done], lw=1, color="#1f77b4")
    a.set_xlabel("env-steps")
    a.set_ylabel("episode return (training)")
    a.grid(alpha=0.3)
    if done:
        key = arrival_key(done[0])
        b.plot([int(r["env_steps"]) for r in done], [float(r[key]) for r in done], lw=1, color="#9ecae1",
               label=f"training {key}")  # fmt: skip
    if val:
        key = arrival_key(val[0])
        b.plot([int(r["env_steps"]) for r in val], [float(r[key]) for r in val], marker="o", ms=3, color="#2ca02c",
               label=f"validation {key}")  # fmt: skip
    b.set_xlabel("env-steps")
    b.set_ylabel("arrival [%]")
    b.legend(fontsize=8)
    b.grid(alpha=0.3)
    with atomic_path(run / "curves.png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)


class _Board:
    """TensorBoard scalars when tensorboard is installed (silently nothing otherwise)."""

    def __init__(self, run: Path, enabled: bool) -> None:
        self.writer = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(run / "tensorboard"))
            except ImportError:
                pass

    def log(self, row: dict, step: int, prefix: str) -> None:
        if self.writer is None:
            return
        for k, v in row.items():
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                self.writer.add_scalar(f"{prefix}/{k}", v, step)
        self.writer.flush()


# --------------------------------------------------------------------------- the run


def _param_groups(policy: ActorCritic, cfg: PPOConfig) -> list[dict]:
    """Adam groups: the policy's mean (encoder, IL head or policy head) at lr; the critic at
    value_lr; with il-mean the policy head, which then only sets the spread, at spread_lr."""
    model = policy.model
    critic = list(model.value_head.parameters())
    if policy.critic_encoder is not None:
        critic += list(policy.critic_encoder.parameters())
    spread = list(model.policy_head.parameters()) if cfg.beta_param == "il-mean" else []
    taken = {id(p) for p in critic + spread}
    mean = [p for p in policy.parameters() if p.requires_grad and id(p) not in taken]
    groups = [{"params": mean, "lr": cfg.lr}, {"params": critic, "lr": cfg.value_lr or cfg.lr}]
    if spread:
        groups.append({"params": spread, "lr": cfg.spread_lr or cfg.lr})
    return groups


def _last_good(out: Path) -> str:
    path = out / "checkpoint" / "config.json"
    if not path.is_file():
        return "stopped before the first checkpoint"
    iteration = read_config(out / "checkpoint").get("iteration")
    return f"stopped; the last good checkpoint is {out / 'checkpoint'} (iteration {iteration})"


def run(cfg: PPOConfig, control: PPOControl, progress: Progress | None = None) -> dict:
    store, out = Path(control.store), Path(control.out)
    dist = init_distributed(control.device)
    device = dist.device
    if cfg.num_envs % dist.world:
        raise InputError(f"--num-envs {cfg.num_envs} must divide among {dist.world} processes")
    envs = cfg.num_envs // dist.world
    reader = ScenarioStore(store)
    ids = subset_ids(reader.ids(control.split), control.subset, control.split, store)
    init_cfg = read_config(control.init)
    key = fingerprint({"config": cfg.to_dict(), "store": store_hash(store), "ids": ids,
                       "init": init_cfg.get("fingerprint") or str(Path(control.init).resolve())})  # fmt: skip
    claim_output_dir(out, "config.json", key, "a training run", resume=control.resume)
    if control.resume and not (out / "checkpoint" / "trainer.pt").is_file():
        # Interrupted before its first checkpoint: nothing to continue, so the same run starts over
        # (its logs held only rows of the lost iterations).
        control = replace(control, resume=False)
        if dist.main:
            for name in ("iterations.csv", "validation.csv"):
                (out / name).unlink(missing_ok=True)
    dist.barrier()

    torch.manual_seed(cfg.seed)
    model, layout, _ = load_init(cfg, Path(control.init), device)
    if cfg.beta_param != "il-mean":  # PPO trains the encoder, the policy and the value heads (il-mean: the IL head too)
        model.il_head.requires_grad_(False)
    bank = ScenarioBank(reader.load(control.split, ids, device=device), cfg.sim_config())
    memory = _memory_check(bank, envs, cfg, layout, device)
    distill = distill_heads(model, bank, layout, cfg, device) if cfg.init_heads is HeadInit.DISTILL else None
    policy = ActorCritic(model, cfg.critic).to(device)
    net = nn.parallel.DistributedDataParallel(policy) if dist.world > 1 else policy
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.Adam(_param_groups(policy, cfg), eps=1e-5)
    env = TrainingEnvs(bank, envs, cfg.seed * 1_000_003 + dist.rank, cfg, layout)
    iteration, env_steps = 0, 0
    if control.resume:
        loaded, _, _ = load_model(out / "checkpoint", device)
        model.load_state_dict(loaded.state_dict())
        trainer = load_trainer(out / "checkpoint")
        if policy.critic_encoder is not None:
            policy.critic_encoder.load_state_dict(trainer["critic"])
        opt.load_state_dict(trainer["optimizer"])
        iteration, env_steps = int(trainer["iteration"]), int(trainer["env_steps"])
        ranks = trainer["ranks"]
        if len(ranks) != dist.world:
            raise InputError(f"{out}: the run was made with {len(ranks)} processes, not {dist.world}")
        mine = ranks[dist.rank]
        env.load_state_dict(mine["env"])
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
    board = _Board(out, dist.main)
    protocol = Protocol.END_AT_ARRIVAL if cfg.end_on_arrival else Protocol.FULL_EPISODE
    train_metrics = metrics(protocol)
    best_metric = primary(cfg.val_protocol).name

    t_steps, d = cfg.rollout_steps, cfg.dynamics.action_dim
    n_tok = layout.num_tokens
    buf_values = torch.zeros(t_steps, envs, n_tok, 7, device=device)
    buf_mask = torch.zeros(t_steps, envs, n_tok, dtype=torch.bool, device=device)
    buf_unit = torch.zeros(t_steps, envs, d, device=device)
    buf_logp, buf_value, buf_reward, buf_done = (torch.zeros(t_steps, envs, device=device) for _ in range(4))
    if dist.main and cfg.val_every and iteration == 0:  # where PPO starts from, for the curves and RUN/best
        rng = rng_states(device)
        val = validate(model, layout, store, cfg.val_split, cfg.val_limit, cfg.val_agents, cfg.val_idm,
                       cfg.val_protocol, device, "ppo")  # fmt: skip
        set_rng_states(rng, device)
        truncate_csv(out / "validation.csv", -1, "iteration")
        append_csv(out / "validation.csv", [{"iteration": 0, "env_steps": 0, **val}])
        info = {"policy": "ppo", "iteration": 0, "env_steps": 0, "run": str(out), "fingerprint": key}
        save_checkpoint(out / "best", model, layout, {**info, "validation": val})
    dist.barrier()
    start = time.perf_counter()
    iterations_this_run, stopped = 0, False
    while iteration < cfg.iterations:
        # ---------------------------------------------------------------- rollout
        t0 = time.perf_counter()
        model.eval()
        finished: list[dict[str, torch.Tensor]] = []
        with torch.no_grad():
            for k in range(t_steps):
                values, mask = env.observe()
                buf_values[k], buf_mask[k] = values, mask
                unit, logp, _, value = policy(*compact(values, mask, layout))
                step = env.step(model.to_action(unit))
                reward = step.reward
                if step.final_tokens is not None:  # bootstrap the time limit (and arrival) with V(final state)
                    v_final = policy(*compact(*step.final_tokens, layout))[3]
                    reward = reward.index_add(0, torch.nonzero(step.truncated, as_tuple=True)[0], cfg.gamma * v_final)
                if step.finished is not None:
                    finished.append(step.finished)
                buf_unit[k], buf_logp[k], buf_value[k] = unit, logp, value
                buf_reward[k], buf_done[k] = reward, step.ended.to(torch.float32)
            if not bool(torch.isfinite(buf_reward).all()):
                raise InputError(f"{out}: iteration {iteration}: non-finite reward; {_last_good(out)}")
            # ------------------------------------------------------------ GAE
            next_value = policy(*compact(*env.observe(), layout))[3]
            adv, returns = gae(buf_reward, buf_value, buf_done, next_value, cfg.gamma, cfg.gae_lambda)
        t_rollout = time.perf_counter() - t0

        # ---------------------------------------------------------------- update
        t1 = time.perf_counter()
        model.train()
        b = t_steps * envs
        f_values, f_mask = buf_values.view(b, n_tok, 7), buf_mask.view(b, n_tok)
        f_unit, f_logp, f_adv = buf_unit.view(b, d), buf_logp.view(b), adv.view(b)
        f_ret, f_val = returns.view(b), buf_value.view(b)
        n_mb = math.ceil(b / cfg.minibatch_size)
        policy_on = 0.0 if iteration < cfg.value_warmup else 1.0
        stats = {"pg_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
        updates, kl_stop = 0, False
        for _epoch in range(cfg.epochs):
            perm = torch.randperm(b, device=device)
            for chunk in perm.chunk(n_mb):
                _, newlogp, entropy, newvalue = net(*compact(f_values[chunk], f_mask[chunk], layout), f_unit[chunk])
                logratio = newlogp - f_logp[chunk]
                ratio = logratio.exp()
                a = f_adv[chunk]
                if cfg.norm_adv and a.numel() > 1:
                    a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - cfg.clip, 1 + cfg.clip)).mean()
                if cfg.clip_value is None:
                    value_loss = 0.5 * ((newvalue - f_ret[chunk]) ** 2).mean()
                else:
                    clipped = f_val[chunk] + (newvalue - f_val[chunk]).clamp(-cfg.clip_value, cfg.clip_value)
                    value_loss = 0.5 * torch.max((newvalue - f_ret[chunk]) ** 2, (clipped - f_ret[chunk]) ** 2).mean()
                ent = entropy.mean()
                loss = policy_on * (pg_loss - cfg.ent_coef * ent) + cfg.value_coef * value_loss
                terms = torch.stack([pg_loss, value_loss, ent, loss])
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfrac = ((ratio - 1).abs() > cfg.clip).float().mean()
                vals = torch.cat([terms, approx_kl[None], clipfrac[None]]).tolist()
                for name, v in (("value", vals[1]), ("entropy", vals[2]), ("policy", vals[0]), ("total", vals[3])):
                    if not math.isfinite(v):  # the value first: non-finite values make the advantages so
                        raise InputError(f"{out}: iteration {iteration}: non-finite {name} loss; {_last_good(out)}")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                opt.step()
                updates += 1
                for name, v in zip(stats, (vals[0], vals[1], vals[2], vals[4], vals[5]), strict=True):
                    stats[name] += v
                if cfg.target_kl is not None and vals[4] > 1.5 * cfg.target_kl:  # SB3's early stop
                    kl_stop = True
                    break
            if kl_stop:
                break
        t_update = time.perf_counter() - t1
        iteration += 1
        env_steps += b * dist.world
        iterations_this_run += 1

        # ---------------------------------------------------------------- log
        var = f_ret.var()
        explained = float(1 - (f_ret - f_val).var() / var) if float(var) > 0 else float("nan")
        if finished:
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
               "explained_variance": round(explained, 4), "updates": updates, "lr": cfg.lr,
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
                rng = rng_states(device)
                val = validate(model, layout, store, cfg.val_split, cfg.val_limit, cfg.val_agents, cfg.val_idm,
                       cfg.val_protocol, device, "ppo")  # fmt: skip
                set_rng_states(rng, device)
                vrow = {"iteration": iteration, "env_steps": env_steps, **val}
                append_csv(out / "validation.csv", [vrow])
                board.log(vrow, env_steps, "validation")
            info = {
                "policy": "ppo",
                "iteration": iteration,
                "env_steps": env_steps,
                "run": str(out),
                "fingerprint": key,
            }
            if save:
                trainer = {"optimizer": opt.state_dict(), "iteration": iteration, "env_steps": env_steps,
                           "ranks": ranks, "critic": policy.critic_state()}  # fmt: skip
                save_checkpoint(out / "checkpoint", model, layout, info, trainer)
            if val is not None and val[best_metric] > best_validation(out, best_metric):
                save_checkpoint(out / "best", model, layout, {**info, "validation": val})
            if save:
                _plot(out)
        dist.barrier()
        if over:
            break
    digest = weight_digest(policy)
    (out / "ranks").mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        out / "ranks" / f"rank-{dist.rank}.json", {"rank": dist.rank, "world": dist.world, "sha256": digest}
    )
    summary = {"iterations": iteration, "env_steps": env_steps, "seconds": round(time.perf_counter() - start, 2),
               "stopped_early": stopped, "weights_sha256": digest}  # fmt: skip
    if dist.main:
        if rows := read_rows(out / "validation.csv"):
            summary["validation"] = rows[-1]
        write_json_atomic(out / "summary.json", summary)
    dist.barrier()
    return summary


def report(out: Path, summary: dict) -> str:
    val = summary.get("validation")
    tail = ""
    if val:
        arrival = arrival_key(val)
        tail = (f"; validation {arrival} {float(val[arrival]):.1f} %, OR {float(val['OR']):.1f} %, "
                f"CR {float(val['CR']):.1f} %")  # fmt: skip
    steps = f"{summary['iterations']} iterations, {summary['env_steps']} env-steps"
    return f"{out}: {steps} in {summary['seconds']:.0f} s{tail}"
