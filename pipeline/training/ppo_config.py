"""PPO's configuration (`ecd train ppo`): what is trained and how (`PPOConfig`, fingerprinted;
training scale per preset in `PRESETS`), and where and for how long (`PPOControl`, not). Every
default lives here; no torch is imported, so the CLI shows these defaults without loading the
trainer. docs/ppo.md gives the reasons for the defaults."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from model.presets import BETA_PARAMS, BetaParam, Preset
from pipeline.util.config_cli import RUN_CONTROL, VALIDATION
from pipeline.util.defaults import DEFAULT_STORE
from pipeline.util.device import Device, resolve_device
from pipeline.util.input_error import InputError
from pipeline.util.stage_choices import AnchorKL, Critic, GradClip, HeadInit, RewardScaling
from sim.choices import Agents, Dynamics, IdmMode, Protocol
from sim.option_field import opt
from sim.reward import RewardConfig, ends_at_failure

# Training scale per preset (the model's size comes from the init checkpoint and must match).
PRESETS = {
    "tiny": {"num_envs": 256, "rollout_steps": 20, "minibatch_size": 1280, "total_steps": 2_000_000},
    "fast": {"num_envs": 256, "rollout_steps": 20, "minibatch_size": 1280, "total_steps": 16_000_000},
    "paper": {"num_envs": 400, "rollout_steps": 25, "minibatch_size": 2500, "total_steps": 16_000_000},
}


SCALE = "Training scale (default: the preset's)"


@dataclass(frozen=True)
class PPOControl:
    """Data, run directory and how long this invocation may go (not fingerprinted)."""

    store: Path = opt(help="Scenario store.", cli_default=DEFAULT_STORE)
    out: Path = opt(help="Run directory.", cli_default=Path("runs/ppo"))
    init: Path = opt(help="The IL checkpoint PPO starts from (IL_RUN/checkpoint).")
    subset: Path | None = opt(None, "The K training scenarios (a subset manifest; default: the whole split).")
    split: str = opt("train", "Split: train, val or test.")
    resume: bool = opt(False, "Continue the run in --out (same configuration).", panel=RUN_CONTROL)
    device: str = opt("cpu", "auto (cuda when available), cpu or cuda.", cli_type=Device, cli_default=Device.AUTO,
                      convert=resolve_device)  # fmt: skip
    max_minutes: float | None = opt(None, "Stop (and save) after this many minutes.", panel=RUN_CONTROL)
    stop_after_iterations: int | None = opt(None, "Stop (and save) after N iterations.", min=1, panel=RUN_CONTROL)


@dataclass(frozen=True)
class PPOConfig:
    preset: Preset = opt(Preset.TINY, "Training scale; the init checkpoint's model must be this size.")
    dynamics: Dynamics = opt(Dynamics.BICYCLE, "Action space (PPO: bicycle).")
    num_envs: int = opt(PRESETS["tiny"]["num_envs"], "Parallel episodes, all processes.", min=1, panel=SCALE,
                        show_default=False)  # fmt: skip
    rollout_steps: int = opt(PRESETS["tiny"]["rollout_steps"], "Steps per env per iteration.", min=1, panel=SCALE,
                             show_default=False)  # fmt: skip
    total_steps: int = opt(PRESETS["tiny"]["total_steps"], "Env-steps in all, all processes (tiny 2M, paper 16M).",
                           min=1, panel=SCALE, show_default=False)  # fmt: skip
    # the policy's (encoder, heads); the paper's 3e-4 moves a precise policy too far (docs/ppo.md)
    lr: float = opt(3e-5, "The policy's Adam learning rate (the paper: 3e-4).")
    value_lr: float | None = opt(1e-3, "The value head's and the separate critic's learning rate (none: --lr).")
    spread_lr: float | None = opt(1e-3, "il-mean: the policy head's learning rate, which only sets the spread "
                                  "(none: --lr; 0: frozen).")  # fmt: skip
    epochs: int = opt(1, "Passes over each rollout.", min=1)
    minibatch_size: int = opt(PRESETS["tiny"]["minibatch_size"], "Samples per optimiser step per process (at most).",
                              min=1, panel=SCALE, show_default=False)  # fmt: skip
    gamma: float = opt(0.99, "Discount.")
    gae_lambda: float = opt(0.9, "GAE lambda.")
    clip: float = opt(0.2, "PPO ratio clipping range.")
    max_grad_norm: float = opt(0.5, "Gradient-norm clip.")
    grad_clip: GradClip = opt(GradClip.JOINT, "joint: one norm over policy and critic; separate: each its own.")
    # the paper's table: w_ent, w_value = 1, 0.01 (SPEC §5); w_ent = 1 drives the Beta to uniform (docs/ppo.md).
    # w_value only weighs a critic that shares the encoder
    ent_coef: float = opt(0.01, "w_ent (the paper's table: 1).")
    value_coef: float = opt(0.5, "w_value (the paper's table: 0.01).")
    norm_adv: bool = opt(True, "Normalise advantages per minibatch.")
    clip_value: float | None = opt(None, "Value-loss clipping range (none: unclipped).")
    target_kl: float | None = opt(None, "Stop an update's epochs once a minibatch's approx-KL exceeds 1.5x this.")
    beta_offset: float = opt(1.0, "alpha, beta = softplus + this (1 CaRL, 0 Roach).")
    beta_param: BetaParam = opt(BetaParam.IL_MEAN, "Beta outputs: alpha-beta (paper), mean-concentration, il-mean "
                                "(model/presets.py).")  # fmt: skip
    init_heads: HeadInit = opt(HeadInit.FRESH, "Policy/value heads: fresh or distilled from IL.")
    distill_steps: int = opt(300, "init-heads distill: optimiser steps fitting the policy head to the IL head.", min=0)
    init_std: tuple[float, ...] = opt((0.5, 0.005), "Initial spread (a [m/s²], κ [1/m]) of non-alpha-beta policies.")
    value_warmup: int = opt(20, "Iterations that train the value only (the policy waits for useful advantages).",
                            min=0)  # fmt: skip
    # the value's encoder: its own small one (the pilot's choice, docs/ppo.md), a copy of the policy's (separate),
    # the policy's latent with (shared) or without (detached) gradient
    critic: Critic = opt(Critic.SMALL, "The value's encoder: a separate copy, shared, detached, or a small one of "
                         "its own.")  # fmt: skip
    token_buckets: int = opt(4, "Encode each batch in this many runs of similar token counts (speed).", min=1)
    train_agents: Agents = opt(Agents.LOG, "Other objects while training: log or reactive.")
    train_idm: IdmMode = opt(IdmMode.WAYMAX, "Reactive training agents' conventions.")
    end_on_collision: bool | None = opt(None, "A collision ends a training episode (default: the reward form's; "
                                        "bounded, carl: yes, authors: no).")  # fmt: skip
    end_on_offroad: bool | None = opt(None, "Offroad ends a training episode (default: as --end-on-collision).")
    end_on_arrival: bool = opt(False, "Arrival ends a training episode.")
    reward: RewardConfig = opt(factory=RewardConfig)
    seed: int = opt(0, "Seed of initialisation, scenario streams and actions.")
    val_every: int = opt(10, "Validation every n iterations (0: never).", min=0, panel=VALIDATION)
    val_split: str = opt("val", "Validation split.", panel=VALIDATION)
    val_limit: int | None = opt(None, "Only the first N scenarios.", min=1, panel=VALIDATION)
    val_subset: str | None = opt(None, "Validate on a subset manifest of --val-split (held-out training scenarios: "
                                 "`ecd sample --exclude K`).", panel=VALIDATION)  # fmt: skip
    val_agents: Agents = opt(Agents.LOG, "log or reactive.", panel=VALIDATION)
    val_idm: IdmMode = opt(IdmMode.WAYMAX, "Reactive agents' conventions.", panel=VALIDATION)
    val_protocol: Protocol = opt(Protocol.FULL_EPISODE, "full-episode or end-at-arrival.", panel=VALIDATION)
    checkpoint_every: int = opt(10, "Iterations between checkpoints (and always at the end).", min=1,
                                panel=RUN_CONTROL)  # fmt: skip
    reward_scaling: RewardScaling = opt(RewardScaling.NONE, "return-std: rewards / running std of the discounted "
                                        "return (issue 28).")  # fmt: skip
    # (issue 28, docs/ppo-experiments.md "E4")
    anchor_coef: float | None = opt(None, "Weight of KL(policy || the start) in the loss (0: off). Default: 1 where "
                                    "the start is the IL policy (--beta-param il-mean, or --init-heads distill), "
                                    "else 0.", min=0.0)  # fmt: skip
    # Issue 40's levers (in the fingerprint only when set: runs made before them keep theirs, `to_dict`):
    anchor_kl: AnchorKL = opt(AnchorKL.FULL, "The anchor's KL: full, or mean (the mean's shift at the start's "
                              "spread; the spread free).")  # fmt: skip
    anchor_anneal_steps: int | None = opt(None, "The anchor's weight falls linearly to 0 over these env-steps.", min=1)
    anchor_target: float | None = opt(None, "A KL target [nats]: the anchor's weight doubles above 1.5x it and "
                                      "halves below it / 1.5.")  # fmt: skip
    bc_coef: float = opt(0.0, "Weight of a behaviour-cloning term (IL's L1 of the mean on --bc-tokens' rows).",
                         min=0.0)  # fmt: skip
    bc_tokens: str | None = opt(None, "Token shards (`ecd tokenise`, a folder) whose rows of the K scenarios the BC "
                                "term fits.")  # fmt: skip
    bc_batch_size: int = opt(256, "BC rows per optimiser step.", min=1)

    @classmethod
    def from_options(cls, values: dict) -> PPOConfig:
        """The configuration from the options given: the preset's training scale where they name none."""
        values = dict(values)
        preset = values.pop("preset", Preset.TINY)
        if preset not in PRESETS:
            raise InputError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
        return cls(preset=preset, **{**PRESETS[preset], **values})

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
        d = asdict(self) | {"reward": self.reward.to_dict()}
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


def run_record_options(record: dict, path: Path) -> dict:
    """A PPO run's config.json as `ecd train ppo`'s options: its configuration and inputs (not its
    run folder: --out names the new one)."""
    if record.get("policy") != "ppo":
        kind = f"ecd train {record['policy']}" if "policy" in record else "another stage"
        raise InputError(f"--config {path}: a record of {kind}, not of ecd train ppo")
    return {**record["config"], **{k: record[k] for k in ("store", "init", "split", "subset") if k in record}}
