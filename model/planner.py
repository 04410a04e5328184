"""A trained network as a planner (the planner interface of sim/planners.py).

`LearnedPlanner.load(CKPT)` rebuilds the network from a checkpoint directory; `act` tokenises the
simulator state (model/tokens.py) and runs the checkpoint's acting head (IL: the IL head; PPO:
the Beta policy's mean), in the checkpoint's dynamics.
"""

from __future__ import annotations

from pathlib import Path

import torch

from model.checkpoint import load_model
from model.network import EasyChauffeur, compact
from model.tokens import TokenLayout, observe
from sim.choices import Dynamics
from sim.env import SimState, Simulator
from sim.errors import UserError


def checkpoint_planner_name(path: Path, config: dict) -> str:
    """How episodes name the planner of checkpoint `path` (its config.json as read by read_config):
    POLICY-DYNAMICS:RUN, RUN being the run folder of RUN/checkpoint (or the folder itself)."""
    run = path.parent.name if path.name == "checkpoint" else path.name
    return f"{config.get('policy', 'il')}-{config['dynamics']}:{run}"


class LearnedPlanner:
    """Tokenise the state, run the model's acting head (IL head, or the PPO policy's Beta mean)."""

    def __init__(self, model: EasyChauffeur, layout: TokenLayout, name: str) -> None:
        self.model, self.layout, self.name = model, layout, name
        self.dynamics: Dynamics = model.dynamics

    @classmethod
    def load(cls, path: Path, dynamics: Dynamics | str | None = None, device: str | torch.device = "cpu"):
        model, layout, config = load_model(Path(path), device)
        path = Path(path)
        planner = cls(model, layout, checkpoint_planner_name(path, config))
        if dynamics is not None and Dynamics.parse(dynamics) is not planner.dynamics:
            raise UserError(f"{path}: checkpoint acts with {planner.dynamics} dynamics, not {dynamics}; "
                            "leave --dynamics out")  # fmt: skip
        return planner

    @torch.no_grad()
    def act(self, sim: Simulator, state: SimState) -> torch.Tensor:  # (B, d)
        device = state.yaw.device
        if next(self.model.parameters()).device != device:
            self.model.to(device)
        was_training = self.model.training
        self.model.eval()
        tok = observe(sim, state, self.layout)
        values, mask = compact(tok.values, tok.mask, self.layout)
        action = self.model.act(values, mask).to(state.yaw.dtype)
        self.model.train(was_training)
        return action
