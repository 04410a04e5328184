"""A bank of K scenarios from which a batch of N environment slots draws (PPO's per-slot resets).

The simulator derives static tensors from its scenarios once (route, road-edge points, IDM paths,
which objects IDM drives; sim/env.py). `ScenarioBank` builds one `Simulator` over all K
scenarios, then

- `simulator(index)` (N,) gives a Simulator of N slots whose every per-scenario tensor is the
  bank's row index[i] (a gather, no re-derivation);
- `assign(sim, slots, index)` loads bank rows `index` (M,) into slots `slots` (M,) of such a
  simulator in place, so a slot whose episode ended gets its next scenario at a cost that grows
  with M, not with N or K;
- `initial_state(index)` (M,) is those scenarios' reset state, to put into the slots: a
  scenario's reset is a function of the scenario and the configuration alone (the Ego-Shift draw
  is keyed by scenario and seed), so each is computed once, the first time it is asked for, and
  gathered after (K states of about 23 KB each at 128 object slots).

Slots share the bank's padding (object slots A, road-edge points, route segments), so they mix
freely. The bank drops the raw roadgraph samples after deriving the road edges from them: the
simulator and the tokeniser never read them again, and at WOMD sizes they are most of the memory.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from sim.config import SimConfig
from sim.env import SimState, Simulator
from sim.scenario import Scenario
from sim.tree import tree_leaves, tree_map

_NOT_PER_SCENARIO = ("config", "batch", "slots", "bidx")  # Simulator attributes without a scenario axis


def _strip_roadgraph(sc: Scenario) -> Scenario:
    rg = sc.roadgraph
    empty = tree_map(lambda t: t[:, :0], rg)
    return replace(sc, roadgraph=empty)


class ScenarioBank:
    """The simulator of K scenarios whose rows N environment slots gather (module docstring)."""

    def __init__(self, scenario: Scenario, config: SimConfig) -> None:
        self.source = Simulator(scenario, config)
        self.source.scenario = _strip_roadgraph(self.source.scenario)
        # Derived lazily elsewhere (a cached property): made here, so that it is one of the per-scenario tensors
        # that slots gather and `assign` reloads (else a slot keeps the path of the first scenario it observed)
        _ = self.source.sdc_paths
        self.size = scenario.batch_size
        self.ids = tuple(scenario.scenario_id)
        self._initial: SimState | None = None  # (K, ...) reset states, rows valid where _have
        self._have = torch.zeros(self.size, dtype=torch.bool, device=self.source.bidx.device)
        for name, value in vars(self.source).items():
            if name in _NOT_PER_SCENARIO:
                continue
            for t in tree_leaves(value):
                self._check(name, t)

    def _check(self, name: str, t: torch.Tensor) -> torch.Tensor:
        if t.dim() == 0 or t.shape[0] != self.size:
            raise TypeError(f"Simulator.{name}: a tensor of shape {tuple(t.shape)} without the scenario axis")
        return t

    def simulator(self, index: torch.Tensor) -> Simulator:
        """A Simulator of len(index) slots, slot i holding bank scenario index[i]."""
        index = index.to(self.source.bidx.device)
        sim = Simulator.__new__(Simulator)
        for name, value in vars(self.source).items():
            if name not in _NOT_PER_SCENARIO:
                value = tree_map(lambda t: t.index_select(0, index), value)
            setattr(sim, name, value)
        n = index.numel()
        sim.batch, sim.bidx = n, torch.arange(n, device=index.device)
        sim.scenario = replace(sim.scenario, scenario_id=tuple(self.ids[i] for i in index.tolist()))
        return sim

    def assign(self, sim: Simulator, slots: torch.Tensor, index: torch.Tensor) -> None:
        """Slots `slots` (M,) of `sim` (made by `simulator`) now hold bank scenarios `index` (M,)
        (their state: `initial_state(index)`)."""
        if slots.numel() == 0:
            return
        device = self.source.bidx.device
        slots, index = slots.to(device), index.to(device)
        for name, value in vars(self.source).items():
            if name in _NOT_PER_SCENARIO:
                continue
            for src, dst in zip(tree_leaves(value), tree_leaves(getattr(sim, name)), strict=True):
                dst.index_copy_(0, slots, src.index_select(0, index))
        ids = list(sim.scenario.scenario_id)
        for s, i in zip(slots.tolist(), index.tolist(), strict=True):
            ids[s] = self.ids[i]
        sim.scenario = replace(sim.scenario, scenario_id=tuple(ids))

    def initial_state(self, index: torch.Tensor) -> SimState:
        """The reset state (M, ...) of bank scenarios `index` (M,), as `simulator(index).reset()`
        gives it: computed once per scenario, then gathered."""
        index = index.to(self.source.bidx.device)
        missing = torch.unique(index[~self._have[index]])
        if missing.numel():
            fresh = self.simulator(missing).reset()
            if self._initial is None:
                self._initial = tree_map(lambda t: t.new_zeros((self.size, *t.shape[1:])), fresh)
            self._initial = tree_map(lambda all_, new: all_.index_copy_(0, missing, new), self._initial, fresh)
            self._have[missing] = True
        return tree_map(lambda t: t.index_select(0, index), self._initial)

    def bytes_per_scenario(self) -> int:
        """Bytes of one scenario's rows in the simulator's per-scenario tensors."""
        total = sum(t.element_size() * t.numel() for name, v in vars(self.source).items()
                    if name not in _NOT_PER_SCENARIO for t in tree_leaves(v))  # fmt: skip
        return total // max(self.size, 1)
