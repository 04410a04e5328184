"""PPO's network: the IL checkpoint's EasyChauffeur as a Beta policy (`load_init`: dropout off, the
Beta head acting, il-mean's spread initialised), the value beside it (`ActorCritic`: a small
critic encoder of its own, a copy of the policy's, or the policy's latent shared or detached),
the optional distillation of a fresh policy head onto the IL head (`distill_heads`) and Adam's
parameter groups (the policy's mean at lr, the critic at value_lr, il-mean's spread at
spread_lr). Beta samples stay inside [UNIT_EPS, 1 − UNIT_EPS].
"""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import torch
from torch import nn

from model.checkpoint import load_model, read_config
from model.network import UNIT_EPS, EasyChauffeur, LateFusionEncoder, compact
from model.presets import PRESETS, Preset
from model.tokens import TokenLayout, observe
from pipeline.training.ppo_config import PPOConfig
from pipeline.util.input_error import InputError
from pipeline.util.stage_choices import AnchorKL, Critic, GradClip
from sim.bank import ScenarioBank

MIN_RUN = 128  # samples per run of ActorCritic.encode at least (a rollout of 256 envs: 2 runs; a minibatch of 1,280: 4)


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


class ActorCritic(nn.Module):
    """The model's encoder + Beta policy, and the value, as one module (so DDP sees one forward).

    critic: `shared` (the value head on the policy's latent: the value loss trains the encoder too,
    SB3's default), `detached` (on the policy's latent without gradient into the encoder),
    `separate` (the value head on its own encoder, a copy of the IL encoder: cleanrl's separate
    networks; the policy's encoder then only learns from the policy loss) or `small` (its own
    late-fusion encoder, `fast`'s, freshly initialised: a separate critic at a fraction of a
    transformer's cost)."""

    def __init__(self, model: EasyChauffeur, layout: TokenLayout, critic: Critic = Critic.SMALL,
                 token_buckets: int = 1, anchor: EasyChauffeur | None = None,
                 anchor_kl: AnchorKL = AnchorKL.FULL) -> None:  # fmt: skip
        super().__init__()
        self.model, self.layout, self.critic = model, layout, Critic(critic)
        self.token_buckets = max(int(token_buckets), 1)
        # the starting policy, frozen: forward(..., with_kl=True) gives KL(π ‖ π_start) per sample (`anchor_coef`),
        # or with anchor_kl `mean` KL(π at π_start's spread ‖ π_start) (`at_spread`)
        self.anchor = anchor.requires_grad_(False).eval() if anchor is not None else None
        self.anchor_kl = AnchorKL(anchor_kl)
        self.critic_encoder: nn.Module | None = None
        if self.critic is Critic.SEPARATE:
            self.critic_encoder = copy.deepcopy(model.encoder)
        elif self.critic is Critic.SMALL:
            hidden = model.value_head[0].in_features
            small = replace(PRESETS[Preset.FAST], hidden=hidden)
            self.critic_encoder = LateFusionEncoder(small).to(next(model.parameters()).device)

    def encode(self, values: torch.Tensor, mask: torch.Tensor, with_anchor: bool = False) -> tuple[torch.Tensor, ...]:
        """(policy latent (B, H), critic latent (B, H) or None), and with_anchor the anchor's latent
        (B, H) (no gradient), of tokens in the layout's slots.

        A late-fusion encoder takes the batch as it is (it sees valid tokens only). A transformer
        takes it sorted by token count and cut into `token_buckets` runs (of at least MIN_RUN
        samples: a smaller run costs more in per-call overhead than its padding), each compacted
        on its own (model/network.py `compact`), so a sample with few tokens is not padded to the
        batch's largest: the same latents (up to summation order) for half the token slots or
        fewer."""
        encoders = (self.model.encoder, self.critic_encoder, self.anchor.encoder if with_anchor else None)
        latents: list[torch.Tensor | None] = [None, None, None]
        in_runs = []  # the transformers' positions in `encoders`
        for i, e in enumerate(encoders):
            if isinstance(e, LateFusionEncoder):
                latents[i] = e(values, mask)
            elif e is not None:
                in_runs.append(i)
        if in_runs:
            for i, latent in zip(in_runs, self._in_runs([encoders[i] for i in in_runs], values, mask), strict=True):
                latents[i] = latent
        return tuple(latents) if with_anchor else (latents[0], latents[1])

    def _in_runs(self, encoders: list[nn.Module], values: torch.Tensor, mask: torch.Tensor) -> list[torch.Tensor]:
        """Each encoder's latents (B, H) of the batch taken in `token_buckets` runs of similar
        token counts, each compacted on its own (`encode`)."""
        b = values.shape[0]
        runs = min(self.token_buckets, max(b // MIN_RUN, 1))
        if runs == 1:
            v, m = compact(values, mask, self.layout)
            return [e(v, m) for e in encoders]
        order = torch.argsort(mask.sum(dim=1), stable=True)  # (B,) fewest tokens first
        parts: list[list[torch.Tensor]] = [[] for _ in encoders]
        for idx in order.chunk(runs):
            v, m = compact(values[idx], mask[idx], self.layout)
            for part, e in zip(parts, encoders, strict=True):
                part.append(e(v, m))
        back = torch.empty_like(order)
        back[order] = torch.arange(b, device=order.device)  # the inverse permutation
        return [torch.cat(part).index_select(0, back) for part in parts]

    def forward(self, values, mask, unit=None, with_kl: bool = False):
        """(unit action (B, d), log-prob (B,), entropy (B,), value (B,)) of tokens (B, N, 7), (B, N)
        in the layout's slots; samples the action when unit is None. with_kl (an anchor is set):
        also KL(π(·|s) ‖ π_start(·|s)) (B,), summed over the action dimensions."""
        latents = self.encode(values, mask, with_anchor=with_kl)
        latent, critic_latent = latents[0], latents[1]
        dist = self.model.policy(latent)
        if unit is None:
            unit = dist.sample().clamp(UNIT_EPS, 1.0 - UNIT_EPS)
        if critic_latent is not None:
            value_in = critic_latent
        else:
            value_in = latent.detach() if self.critic is Critic.DETACHED else latent
        out = (unit, dist.log_prob(unit).sum(-1), dist.entropy().sum(-1), self.model.value(value_in))
        if not with_kl:
            return out
        with torch.no_grad():
            start = self.anchor.policy(latents[2])
        moved = dist if self.anchor_kl is AnchorKL.FULL else at_spread(dist, start, self.model.beta_offset)
        return (*out, beta_kl(moved, start).sum(-1))

    def critic_state(self) -> dict:
        """What the checkpoint's model.pt does not hold (the separate critic's encoder)."""
        return {} if self.critic_encoder is None else self.critic_encoder.state_dict()


def at_spread(p: torch.distributions.Beta, q: torch.distributions.Beta, offset: float) -> torch.distributions.Beta:
    """p's mean at q's spread, per dimension (..., d): with α = m·κ + o, β = (1 − m)·κ + o (the
    mean parameterisations, model/presets.py), the Beta of p's m and q's κ. KL(it ‖ q) is the
    distance of the means alone: 0 when p and q differ in their spread only."""
    kappa_p = p.concentration1 + p.concentration0 - 2 * offset
    m = (p.concentration1 - offset) / kappa_p
    kappa_q = q.concentration1 + q.concentration0 - 2 * offset
    return torch.distributions.Beta(m * kappa_q + offset, (1 - m) * kappa_q + offset, validate_args=False)


def beta_kl(p: torch.distributions.Beta, q: torch.distributions.Beta) -> torch.Tensor:
    """KL(p ‖ q) of two Betas (..., d), computed in float64 and returned in p's dtype. The closed
    form is a difference of lgamma terms of the size of κ log κ: for a narrow Beta (κ ~ 1e4, an IL
    start's spread) one float32 ulp of those terms is ~1e-2 nats, more than the KL of two close
    policies (CI saw 1.4e-5 for a policy and its own copy, one ulp apart in the latent)."""

    def wide(b: torch.distributions.Beta) -> torch.distributions.Beta:
        return torch.distributions.Beta(b.concentration1.double(), b.concentration0.double(), validate_args=False)

    return torch.distributions.kl_divergence(wide(p), wide(q)).to(p.concentration1.dtype)


def critic_parameters(policy: ActorCritic) -> list[nn.Parameter]:
    """The value's own parameters: its head, and its encoder when it has one."""
    critic = list(policy.model.value_head.parameters())
    if policy.critic_encoder is not None:
        critic += list(policy.critic_encoder.parameters())
    return critic


def clip_groups(policy: ActorCritic, mode: GradClip) -> list[list[nn.Parameter]]:
    """The trained parameters as the groups whose gradient norms are clipped each on its own: all
    of them together (`joint`), or the critic's (`critic_parameters`) and the rest (`separate`)."""
    params = [p for p in policy.parameters() if p.requires_grad]
    if GradClip(mode) is GradClip.JOINT:
        return [params]
    critic = {id(p) for p in critic_parameters(policy)}
    return [[p for p in params if id(p) in critic], [p for p in params if id(p) not in critic]]


def clip_gradients(groups: list[list[nn.Parameter]], max_norm: float) -> None:
    """Clip each group's gradient norm (`clip_groups`) to max_norm."""
    for group in groups:
        nn.utils.clip_grad_norm_(group, max_norm)


def param_groups(policy: ActorCritic, cfg: PPOConfig) -> list[dict]:
    """Adam groups: the policy's mean (encoder, IL head or policy head) at lr; the critic at
    value_lr; with il-mean the policy head, which then only sets the spread, at spread_lr (0: the
    spread stays where it starts)."""
    model = policy.model
    critic = critic_parameters(policy)
    spread = list(model.policy_head.parameters()) if cfg.beta_param == "il-mean" else []
    taken = {id(p) for p in critic + spread}
    mean = [p for p in policy.parameters() if p.requires_grad and id(p) not in taken]
    groups = [{"params": mean, "lr": cfg.lr}, {"params": critic, "lr": cfg.value_lr or cfg.lr}]
    if spread:
        groups.append({"params": spread, "lr": cfg.lr if cfg.spread_lr is None else cfg.spread_lr})
    return groups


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
        tok = observe(sim, state, layout)
        values, mask = compact(tok.values, tok.mask, layout)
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
