"""Simulator configuration: every choice the SPEC leaves open is a field here, with its default."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from sim.choices import Agents, Dynamics
from sim.edges import DEFAULT_CACHE_SIZE
from sim.errors import UserError
from sim.idm import IdmParams
from sim.reward import RewardConfig
from sim.scenario import CURRENT_STEP, LAST_STEP
from sim.shift import ShiftConfig


@dataclass(frozen=True)
class SimConfig:
    dynamics: Dynamics = Dynamics.BICYCLE  # SDC action space: bicycle (a, κ) or delta (Δx, Δy, Δyaw)
    agents: Agents = Agents.LOG  # non-SDC objects: log replay or reactive IDM route following
    idm: IdmParams = field(default_factory=IdmParams)
    shift: ShiftConfig = field(default_factory=ShiftConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    first_step: int = CURRENT_STEP  # t of the first controlled step (log copied for 0..first_step)
    last_step: int = LAST_STEP  # episodes end at t = last_step at the latest
    arrival_progress: float = 0.9  # arrival: PR > this with no collision and no offroad so far
    end_on_arrival: bool = True  # an episode ends at arrival (SPEC's text); evaluation sets it from its protocol
    end_on_collision: bool = False  # PPO may prefer to end episodes at the first collision
    end_on_offroad: bool = False
    edge_cache_size: int = DEFAULT_CACHE_SIZE  # road-edge points kept per scenario (sim/edges.py)

    def __post_init__(self) -> None:
        object.__setattr__(self, "dynamics", Dynamics.parse(self.dynamics))
        object.__setattr__(self, "agents", Agents.parse(self.agents))
        if not 0 <= self.first_step < self.last_step:
            raise UserError(f"need 0 <= first_step < last_step, got {self.first_step}, {self.last_step}")
        if self.idm.lookahead <= 1.0:
            raise UserError(f"IDM look-ahead must exceed 1 m, got {self.idm.lookahead}")

    @property
    def action_dim(self) -> int:
        return self.dynamics.action_dim

    def to_dict(self) -> dict:
        return asdict(self) | {"reward": self.reward.to_dict()}
