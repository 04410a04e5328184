"""PPO's arithmetic as pure functions of tensors: GAE(γ, λ) over a rollout, and the loss of one
minibatch with its named terms (clipped surrogate, value loss, entropy, their weighted total, and
the approx-KL and clip fraction that only get logged). pipeline/train_ppo.py calls them; the
reference tests in tests/test_ppo.py and tests/test_ppo_loss.py recompute both by plain loops.
The order of the floating-point operations is part of the contract: a run's weights depend on it.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch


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


@dataclass(frozen=True)
class PPOLoss:
    """The terms of one minibatch's loss, each a 0-d tensor; `total` is the one to backpropagate."""

    pg_loss: torch.Tensor  # clipped surrogate: mean of max(-A·r, -A·clip(r, 1 ± clip))
    value_loss: torch.Tensor  # 0.5 · mean squared error of the value (optionally clipped)
    entropy: torch.Tensor  # mean entropy of the policy
    total: torch.Tensor  # policy_on · (pg_loss − ent_coef · entropy) + value_coef · value_loss
    approx_kl: torch.Tensor  # mean of (r − 1) − log r (no gradient)
    clipfrac: torch.Tensor  # fraction of samples with |r − 1| > clip (no gradient)
    anchor_kl: torch.Tensor  # mean KL(π ‖ π_start) (0 without an anchor); total adds policy_on · anchor_coef · it

    def floats(self) -> dict[str, float]:
        """Every term as a Python float, by name (one host sync): iterations.csv's loss columns."""
        names = [f.name for f in fields(self)]
        with torch.no_grad():
            values = torch.stack([getattr(self, n) for n in names]).tolist()
        return dict(zip(names, values, strict=True))


def ppo_loss(new_logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor, new_value: torch.Tensor,
             old_value: torch.Tensor, returns: torch.Tensor, entropy: torch.Tensor, *, clip: float,
             clip_value: float | None, norm_adv: bool, ent_coef: float, value_coef: float,
             policy_on: float, anchor_kl: torch.Tensor | None = None, anchor_coef: float = 0.0) -> PPOLoss:  # fmt: skip
    """PPO's loss of one minibatch, each argument (B,): log-probabilities of the taken actions under
    the network being trained and at the rollout, the rollout's advantages, the value now and at
    the rollout, the GAE returns and the policy's entropy now. Advantages are normalised within
    the minibatch when norm_adv (and it holds more than one sample); clip_value None leaves the
    value loss unclipped; policy_on 0 trains the value alone (the value warm-up). anchor_kl (B,):
    KL(π ‖ π_start) per sample, weighed by anchor_coef (a pull towards the starting policy)."""
    logratio = new_logp - old_logp
    ratio = logratio.exp()
    a = advantages
    if norm_adv and a.numel() > 1:
        a = (a - a.mean()) / (a.std() + 1e-8)
    pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - clip, 1 + clip)).mean()
    if clip_value is None:
        value_loss = 0.5 * ((new_value - returns) ** 2).mean()
    else:
        clipped = old_value + (new_value - old_value).clamp(-clip_value, clip_value)
        value_loss = 0.5 * torch.max((new_value - returns) ** 2, (clipped - returns) ** 2).mean()
    ent = entropy.mean()
    total = policy_on * (pg_loss - ent_coef * ent) + value_coef * value_loss
    if anchor_kl is None:
        anchor = torch.zeros((), device=total.device)
    else:
        anchor = anchor_kl.mean()
        total = total + policy_on * anchor_coef * anchor
    with torch.no_grad():
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1).abs() > clip).float().mean()
    return PPOLoss(pg_loss, value_loss, ent, total, approx_kl, clipfrac, anchor)
