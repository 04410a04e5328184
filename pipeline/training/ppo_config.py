"""PPO's configuration (`ecd train ppo`): what is trained and how (`PPOConfig`, fingerprinted;
training scale per preset in `PRESETS`), and where and for how long (`PPOControl`, not). Every
default lives here; no torch is imported, so the CLI shows these defaults without loading the
trainer. docs/ppo.md gives the reasons for the defaults."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from model.presets import BETA_PARAMS, BetaParam, Preset
from pipeline.util.input_error import InputError
from pipeline.util.stage_choices import AnchorKL, Critic, GradClip, HeadInit, RewardScaling
from sim.choices import Agents, Dynamics, IdmMode, Protocol
from sim.reward import RewardConfig, ends_at_failure

# Training scale per preset (the model's size comes from the init checkpoint and must match).
PRESETS = {
    "tiny": {"num_envs": 256, "rollout_steps": 20, "minibatch_size": 1280, "total_steps": 2_000_000},
    "fast": {"num_envs": 256, "rollout_steps": 20, "minibatch_size": 1280, "total_steps": 16_000_000},
    "paper": {"num_envs": 400, "rollout_steps": 25, "minibatch_size": 2500, "total_steps": 16_000_000},
}


@dataclass(frozen=True)
class PPOControl:
    """Data, run directory and how long this invocation may go (not fingerprinted)."""

    store: Path
    out: Path
    init: Path  # the IL checkpoint PPO starts from
    subset: Path | None = None  # the K training scenarios (None: the whole split)
    split: str = "train"
    resume: bool = False
    device: str = "cpu"
    max_minutes: float | None = None
    stop_after_iterations: int | None = None


@dataclass(frozen=True)
class PPOConfig:
    preset: Preset = Preset.TINY
    dynamics: Dynamics = Dynamics.BICYCLE
    num_envs: int = PRESETS["tiny"]["num_envs"]  # environment slots over all processes
    rollout_steps: int = PRESETS["tiny"]["rollout_steps"]  # steps per slot per iteration
    total_steps: int = PRESETS["tiny"]["total_steps"]  # env-steps over all processes
    lr: float = 3e-5  # the policy's (encoder, heads); the paper's 3e-4 moves a precise policy too far (docs/ppo.md)
    value_lr: float | None = 1e-3  # the value head's and the separate critic's (None: lr)
    spread_lr: float | None = 1e-3  # il-mean: the policy head's, which only sets the spread κ (None: lr; 0: frozen)
    epochs: int = 1  # passes over each rollout
    minibatch_size: int = PRESETS["tiny"]["minibatch_size"]  # samples per optimiser step per process (at most)
    gamma: float = 0.99
    gae_lambda: float = 0.9
    clip: float = 0.2
    max_grad_norm: float = 0.5
    grad_clip: GradClip = GradClip.JOINT  # one norm over policy and critic, or each its own (issue 28)
    ent_coef: float = 0.01  # the paper's table: w_ent, w_value = 1, 0.01 (SPEC §5); w_ent = 1 drives the Beta
    value_coef: float = 0.5  # to uniform (docs/ppo.md). w_value only weighs a critic that shares the encoder
    norm_adv: bool = True  # advantages normalised per minibatch
    clip_value: float | None = None  # value-loss clipping range (None: unclipped)
    target_kl: float | None = None  # stop an update once a minibatch's approx-KL exceeds 1.5x this (SB3)
    beta_offset: float = 1.0  # α, β = softplus(·) + beta_offset (1: CaRL; 0: plain softplus)
    beta_param: BetaParam = BetaParam.IL_MEAN  # or alpha-beta (the paper), mean-concentration (model/presets.py)
    init_heads: HeadInit = HeadInit.FRESH
    distill_steps: int = 300  # init_heads=distill: optimiser steps fitting the policy head to the IL head
    init_std: tuple[float, ...] = (0.5, 0.005)  # mean-concentration, il-mean: the spread κ starts with (a, κ)
    value_warmup: int = 20  # iterations that train the value only (the policy waits for useful advantages)
    critic: Critic = Critic.SMALL  # the value's encoder: its own small one (the pilot's choice, docs/ppo.md), a copy of
    # the policy's (separate), the policy's latent with (shared) or without (detached) gradient
    token_buckets: int = 4  # the encoders take a batch in this many runs of similar token counts (ActorCritic.encode)
    train_agents: Agents = Agents.LOG
    train_idm: IdmMode = IdmMode.WAYMAX
    end_on_collision: bool | None = None  # None: the reward form's (bounded, carl: True; authors: False)
    end_on_offroad: bool | None = None  # None: as end_on_collision
    end_on_arrival: bool = False
    reward: RewardConfig = field(default_factory=RewardConfig)
    seed: int = 0
    val_every: int = 10  # iterations between closed-loop validations (0: never)
    val_split: str = "val"
    val_limit: int | None = None
    val_subset: str | None = None  # a subset manifest of val_split (model selection on held-out training scenarios)
    val_agents: Agents = Agents.LOG
    val_idm: IdmMode = IdmMode.WAYMAX
    val_protocol: Protocol = Protocol.FULL_EPISODE
    checkpoint_every: int = 10  # iterations between checkpoints (and always at the end)
    reward_scaling: RewardScaling = RewardScaling.NONE  # return-std: rewards / running std of the return (issue 28)
    anchor_coef: float | None = None  # weight of KL(π ‖ π_start) on the update's states, a pull towards the start
    # (0: off). None: 1 where the start is the IL policy (il-mean, or heads distilled from it), 0 for fresh heads of
    # another parametrisation, whose start is untrained (issue 28, docs/ppo-experiments.md "E4")
    # Issue 40's levers (in the fingerprint only when set: runs made before them keep theirs, `to_dict`):
    anchor_kl: AnchorKL = AnchorKL.FULL  # the anchor's KL: full, or the mean's shift at the start's spread
    anchor_anneal_steps: int | None = None  # the anchor's weight falls linearly to 0 over these env-steps (None: fixed)
    anchor_target: float | None = None  # a KL target [nats]: the weight adapts to hold the anchor's KL near it
    bc_coef: float = 0.0  # weight of a behaviour-cloning term: IL's weighted L1 of the mean on logged states
    bc_tokens: str | None = None  # the token shards (`ecd tokenise`) whose rows of the K scenarios the BC term uses
    bc_batch_size: int = 256  # BC rows per optimiser step

    def __post_init__(self) -> None:
        for name, parse in (("dynamics", Dynamics.parse), ("train_agents", Agents.parse),
                            ("val_agents", Agents.parse), ("val_protocol", Protocol.parse)):  # fmt: skip
            object.__setattr__(self, name, parse(getattr(self, name)))
        kinds = (("init_heads", HeadInit), ("train_idm", IdmMode), ("val_idm", IdmMode), ("critic", Critic),
                 ("grad_clip", GradClip), ("reward_scaling", RewardScaling), ("anchor_kl", AnchorKL))  # fmt: skip
        for name, kind in kinds:
            try:
                object.__setattr__(self, name, kind(getattr(self, name)))
            except ValueError:
                choices = ", ".join(k.value for k in kind)
                raise InputError(
                    f"unknown --{name.replace('_', '-')} {getattr(self, name)!r}; expected {choices}"
                ) from None
        for name in ("end_on_collision", "end_on_offroad"):  # authors: every episode to its end, as Waymax's
            if getattr(self, name) is None:
                object.__setattr__(self, name, ends_at_failure(self.reward.form))
        if self.anchor_coef is None:
            starts_at_il = self.beta_param == "il-mean" or self.init_heads is not HeadInit.FRESH
            object.__setattr__(self, "anchor_coef", 1.0 if starts_at_il else 0.0)
        if self.preset not in PRESETS:
            raise InputError(f"unknown preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
        if self.dynamics is not Dynamics.BICYCLE:
            raise InputError("PPO acts in the bicycle action space (SPEC §4); use --dynamics bicycle")
        checks = (
            (self.num_envs >= 1, "--num-envs must be >= 1"),
            (self.rollout_steps >= 1, "--rollout-steps must be >= 1"),
            (self.total_steps >= 1, "--total-steps must be >= 1"),
            (self.lr > 0 and (self.value_lr is None or self.value_lr > 0), "--lr and --value-lr must be > 0"),
            (self.spread_lr is None or self.spread_lr >= 0, "--spread-lr must be >= 0 (0: the spread frozen)"),
            (self.epochs >= 1 and self.minibatch_size >= 1, "--epochs and --minibatch-size must be >= 1"),
            (0 <= self.gamma <= 1 and 0 <= self.gae_lambda <= 1, "--gamma and --gae-lambda must be in [0, 1]"),
            (self.clip > 0 and self.max_grad_norm > 0, "--clip and --max-grad-norm must be > 0"),
            (self.beta_offset >= 0 and self.anchor_coef >= 0, "--beta-offset and --anchor-coef must be >= 0"),
            (min(self.init_std, default=0) > 0 and self.distill_steps >= 0, "--init-std, --distill-steps must be > 0"),
            (len(self.init_std) == self.dynamics.action_dim, "--init-std needs one number per action dimension"),
            (
                self.beta_param != "il-mean" or self.init_heads is HeadInit.FRESH,
                "--beta-param il-mean is the IL head's own mean: there is nothing to distill (--init-heads fresh)",
            ),
            (self.beta_param in BETA_PARAMS, f"--beta-param must be one of {', '.join(BETA_PARAMS)}"),
            (self.val_every >= 0 and self.checkpoint_every >= 1, "--val-every >= 0, --checkpoint-every >= 1"),
            (self.token_buckets >= 1, "--token-buckets must be >= 1"),
            (self.anchor_anneal_steps is None or self.anchor_anneal_steps >= 1, "--anchor-anneal-steps must be >= 1"),
            (self.anchor_target is None or self.anchor_target > 0, "--anchor-target must be > 0"),
            (
                self.anchor_target is None or (self.anchor_anneal_steps is None and self.anchor_coef > 0),
                "--anchor-target adapts a weight > 0 (--anchor-coef) and excludes --anchor-anneal-steps",
            ),
            (self.bc_coef >= 0 and self.bc_batch_size >= 1, "--bc-coef must be >= 0, --bc-batch-size >= 1"),
            ((self.bc_coef > 0) == (self.bc_tokens is not None), "--bc-coef > 0 and --bc-tokens go together"),
        )
        for ok, message in checks:
            if not ok:
                raise InputError(message)
        object.__setattr__(self, "preset", Preset(self.preset))
        object.__setattr__(self, "beta_param", BetaParam(self.beta_param))

    @property
    def iterations(self) -> int:
        return math.ceil(self.total_steps / (self.num_envs * self.rollout_steps))

    def sim_config(self):  # -> sim.config.SimConfig
        """The training episodes' simulator configuration (imports the simulator: torch)."""
        from sim.config import SimConfig
        from sim.idm import IdmParams

        return SimConfig(
            dynamics=self.dynamics, agents=self.train_agents, idm=IdmParams.for_mode(self.train_idm),
            reward=self.reward, end_on_arrival=self.end_on_arrival, end_on_collision=self.end_on_collision,
            end_on_offroad=self.end_on_offroad,
        )  # fmt: skip

    def anchor_weight(self, env_steps: int) -> float:
        """The anchor's weight after `env_steps` env-steps: anchor_coef, annealed linearly to 0 over
        anchor_anneal_steps when set."""
        if self.anchor_anneal_steps is None:
            return float(self.anchor_coef)
        return float(self.anchor_coef) * max(0.0, 1.0 - env_steps / self.anchor_anneal_steps)

    def to_dict(self) -> dict:
        """Every field, less those of LATER_FIELDS at their default: a configuration that does not use
        a lever added later has the fingerprint it had before the lever existed."""
        d = asdict(self)
        for f in fields(self):
            if f.name in LATER_FIELDS and d[f.name] == f.default:
                del d[f.name]
        return d


# Fields added after PPO runs were first committed (issue 40): in `to_dict` only when not at their defaults.
LATER_FIELDS = ("anchor_kl", "anchor_anneal_steps", "anchor_target", "bc_coef", "bc_tokens", "bc_batch_size")


def preset_config(preset: str, **overrides) -> PPOConfig:
    """PPOConfig from a preset's training scale, with the given (non-None) values on top."""
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    values = {**PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None}}
    return PPOConfig(preset=preset, **values)
