"""PPO's environments: N slots of a `ScenarioBank` (sim/bank.py) stepping in one batched
`Simulator`. A slot whose episode ends draws its next scenario from a seeded stream of shuffled
passes over the K bank scenarios and restarts alone (a gather of those slots' rows and of their
scenarios' reset states, each computed once: `ScenarioBank.initial_state`);
the step reports which ends were MDP terminals (a collision or offroad that ends training
episodes) and which were truncations to bootstrap (t = 90, arrival), with the truncated slots'
final observations. The slots' scenarios, simulator state and stream position are a state dict,
so a resumed run continues its in-flight episodes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from model.tokens import TokenLayout, observe
from pipeline.training.ppo_config import PPOConfig
from sim.bank import ScenarioBank
from sim.closed_loop import episode_flags
from sim.env import SimState, Simulator
from sim.tree import tree_items, tree_map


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


def terminal_end(state: SimState, cfg: PPOConfig) -> torch.Tensor:
    """(B,) bool: an episode that ended here ended in an MDP terminal (a collision or offroad that
    ends training episodes); every other end (t = 90, arrival) is a truncation to bootstrap."""
    return (state.collision & cfg.end_on_collision) | (state.offroad & cfg.end_on_offroad)


@dataclass(frozen=True)
class EnvStep:
    """One step of every slot, each (N,) unless noted."""

    reward: torch.Tensor  # float32
    ended: torch.Tensor  # bool: the episode ended at this step (the slot has restarted since)
    truncated: torch.Tensor  # bool: it ended by the time limit or arrival (bootstrap), not a terminal
    final_tokens: tuple[torch.Tensor, torch.Tensor] | None  # (values, mask) of the truncated slots' final states
    finished: dict[str, torch.Tensor] | None  # episode_flags of the ended slots (M,)


def _observe(
    sim: Simulator, state: SimState, layout: TokenLayout, rows: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    tok = observe(sim, state, layout, rows)
    return tok.values, tok.mask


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
        """(values (N, tokens, TOKEN_WIDTH), mask (N, tokens)) of every slot's current state."""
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
            if trunc.numel():  # tokens of those slots alone
                final_tokens = _observe(self.sim, state, self.layout, trunc)
            nxt = self.stream.next(slots.numel()).to(slots.device)
            self.bank.assign(self.sim, slots, nxt)
            fresh = self.bank.initial_state(nxt)
            self.slot_scenario = self.slot_scenario.index_copy(0, slots, nxt)
            state = tree_map(lambda old, new: old.index_copy(0, slots, new), state, fresh)
        self.state = state
        return EnvStep(reward, ended, truncated, final_tokens, finished)

    def state_dict(self) -> dict:
        return {"stream": self.stream.state_dict(), "slot_scenario": self.slot_scenario.cpu(),
                "state": {name: t.cpu() for name, t in tree_items(self.state)}}  # fmt: skip

    def load_state_dict(self, d: dict) -> None:
        self.stream.load_state_dict(d["stream"])
        self.slot_scenario = d["slot_scenario"].to(self.slot_scenario.device)
        self.sim = self.bank.simulator(self.slot_scenario)
        device = self.slot_scenario.device
        # by name, in field order; a state saved before the metric accumulators existed has none (M = 0 then)
        saved = iter(d["state"].get(name, cur).to(device) for name, cur in tree_items(self.state))
        self.state = tree_map(lambda _: next(saved), self.state)
