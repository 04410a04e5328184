"""IL's loss (SPEC §4): the weighted L1 of predicted against labelled actions, as `ecd train il`
minimises it and PPO's optional behaviour-cloning term adds it (pipeline/training/ppo_bc.py)."""

from __future__ import annotations

import torch


def weighted_l1(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss, per-dimension mean |error| (d,)): mean over the batch of Σ_d w_d·|pred_d − target_d|."""
    err = (pred - target).abs()
    return (err * weights).sum(-1).mean(), err.mean(0).detach()
