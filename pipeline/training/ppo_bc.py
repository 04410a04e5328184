"""PPO's optional behaviour-cloning term (issue 40, `--bc-coef`, `--bc-tokens`): IL's weighted L1 of
the policy's mean action against the labelled actions of token shards (`ecd tokenise`: the logged
states and any replays), on the rows of the K scenarios PPO trains on. With the `il-mean` policy
the IL head is the Beta's mean parameter, so the term pulls the mean towards the labels on the
states of the log, where the KL anchor pulls it towards the starting policy on the states PPO
visits.

Each optimiser step draws bc_batch_size rows with a generator seeded by (seed, iteration, step):
a resumed run draws the rows the uninterrupted one would have."""

from __future__ import annotations

import torch

from model.network import EasyChauffeur, compact
from model.tokens import TokenLayout
from pipeline.training.il_config import ILConfig
from pipeline.training.il_loss import weighted_l1
from sim.choices import Dynamics


class BCRows:
    """The labelled rows (M of them) of the K scenarios, in memory on `device` (pipeline/train_ppo.py
    `bc_rows` reads them from the shards)."""

    def __init__(self, values: torch.Tensor, mask: torch.Tensor, action: torch.Tensor, scenarios: int,
                 layout: TokenLayout, dynamics: Dynamics, seed: int, device) -> None:  # fmt: skip
        self.values = values.to(device)  # (M, N, 7) in the layout's slots
        self.mask = mask.to(device)  # (M, N)
        self.action = action.to(device)  # (M, d) in action units
        self.scenarios = int(scenarios)
        self.layout, self.seed = layout, int(seed)
        self.weights = torch.tensor(ILConfig(dynamics=dynamics).raw_loss_weights, device=device)  # (d,)

    @property
    def rows(self) -> int:
        return int(self.action.shape[0])

    def loss(self, model: EasyChauffeur, iteration: int, step: int, batch_size: int) -> torch.Tensor:
        """IL's loss, the mean over batch_size drawn rows of Σ_d w_d·|a_d − a*_d|, with a the mean
        action the policy parameterises (the IL head's: model.forward)."""
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + iteration * 1_009 + step)
        idx = torch.randint(self.rows, (batch_size,), generator=g).to(self.action.device)
        values, mask = compact(self.values[idx], self.mask[idx], self.layout)
        return weighted_l1(model(values, mask), self.action[idx], self.weights)[0]
