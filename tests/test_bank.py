"""ScenarioBank: slots gathered from the bank, and slots reloaded in place, simulate exactly as a
simulator built from those scenarios directly (the reference: `Simulator(select(sc, index))`)."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch

from pipeline.store.loader import ScenarioStore
from sim.bank import ScenarioBank
from sim.batching import select
from sim.config import SimConfig
from sim.env import Simulator
from sim.planners import ConstantVelocityPlanner, ExpertPlanner
from sim.shift import ShiftConfig


def _assert_same(a, b, path="state"):
    for f in fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, torch.Tensor):
            assert torch.equal(va, vb), f"{path}.{f.name} differs"
        else:
            _assert_same(va, vb, f"{path}.{f.name}")


def _run(sim, state, planner, steps):
    outs = []
    for _ in range(steps):
        state, out = sim.step(state, planner.act(sim, state))
        outs.append(out)
    return state, outs


@pytest.fixture(scope="module")
def scenarios(procedural_store):
    reader = ScenarioStore(procedural_store)
    return reader.load("train", reader.ids("train"))


@pytest.mark.parametrize("agents", ["log", "reactive"])
def test_gathered_slots_simulate_like_their_scenarios(scenarios, agents):
    cfg = SimConfig(agents=agents, dynamics="delta", end_on_arrival=False)
    bank = ScenarioBank(scenarios, cfg)
    index = torch.tensor([3, 0, 3, 7, 11])  # repeats allowed
    sim = bank.simulator(index)
    ref = Simulator(select(scenarios, index), cfg)
    assert sim.scenario.scenario_id == ref.scenario.scenario_id
    s_bank, s_ref = sim.reset(), ref.reset()
    _assert_same(s_bank, s_ref)
    s_bank, o_bank = _run(sim, s_bank, ExpertPlanner("delta"), 30)
    s_ref, o_ref = _run(ref, s_ref, ExpertPlanner("delta"), 30)
    _assert_same(s_bank, s_ref)
    for a, b in zip(o_bank, o_ref, strict=True):
        _assert_same(a, b, "out")


def test_assigned_slots_restart_on_their_new_scenarios(scenarios):
    cfg = SimConfig(agents="reactive", end_on_arrival=False)
    bank = ScenarioBank(scenarios, cfg)
    sim = bank.simulator(torch.tensor([0, 1, 2, 3]))
    planner = ConstantVelocityPlanner()
    state, _ = _run(sim, sim.reset(), planner, 12)
    slots, new = torch.tensor([1, 3]), torch.tensor([9, 5])
    bank.assign(sim, slots, new)
    state = sim.reset(state, torch.tensor([False, True, False, True]))
    final, _ = _run(sim, state, planner, 20)
    # The reference: the same four slots, slots 1 and 3 built directly from scenarios 9 and 5.
    ref = Simulator(select(scenarios, torch.tensor([0, 9, 2, 5])), cfg)
    r_state, _ = _run(ref, ref.reset(), planner, 12)
    r_state = ref.reset(r_state, torch.tensor([False, True, False, True]))
    r_final, _ = _run(ref, r_state, planner, 20)
    _assert_same(final, r_final)
    assert sim.scenario.scenario_id == ref.scenario.scenario_id
    # The bank itself is untouched: a fresh gather still gives the original scenarios.
    again = bank.simulator(torch.tensor([1, 3]))
    _assert_same(again.reset(), Simulator(select(scenarios, torch.tensor([1, 3])), cfg).reset())


def test_assigned_slots_observe_their_new_scenarios_in_both_layouts(scenarios):
    """The observation tokens of reloaded slots equal those of a simulator built from their new
    scenarios, in the paper's layout and in the path layout, whose samples come from the SDC's
    logged path (`Simulator.sdc_paths`, cached once per simulator): a slot's path must follow its
    scenario when it is reloaded, even after the slot simulator has observed its first one."""
    from model.tokens import TokenLayout, observe

    cfg = SimConfig(agents="log", end_on_arrival=False)
    for layout in ("paper", "path"):
        tokens = TokenLayout.for_dynamics("bicycle", layout=layout)
        bank = ScenarioBank(scenarios, cfg)
        sim = bank.simulator(torch.tensor([0, 1, 2, 3]))
        state = sim.reset()
        observe(sim, state, tokens)  # the slot simulator's own first observation
        slots, new = torch.tensor([1, 3]), torch.tensor([9, 5])
        bank.assign(sim, slots, new)
        state = sim.reset(state, torch.tensor([False, True, False, True]))
        ref = Simulator(select(scenarios, torch.tensor([0, 9, 2, 5])), cfg)
        got, want = observe(sim, state, tokens), observe(ref, ref.reset(), tokens)
        assert torch.equal(got.mask, want.mask), layout
        assert torch.allclose(got.values, want.values, atol=1e-5), layout


def test_the_bank_keeps_no_raw_roadgraph(scenarios):
    bank = ScenarioBank(scenarios, SimConfig())
    assert bank.source.scenario.roadgraph.xyz.shape[1] == 0
    assert bank.source.road_edges.xyz.shape[1] > 0  # derived before the roadgraph was dropped


@pytest.mark.parametrize("shift", [ShiftConfig(), ShiftConfig("both", 2.0, 0.2, seed=3)])
def test_initial_states_are_the_resets_computed_once(scenarios, shift):
    """`initial_state` equals a fresh reset of the same scenarios (Ego-Shift draws included), in
    any order, with repeats, whether the scenario's state was computed before or not."""
    cfg = SimConfig(agents="reactive", end_on_arrival=False, shift=shift)
    bank = ScenarioBank(scenarios, cfg)
    for index in (torch.tensor([4, 1, 4]), torch.tensor([1, 0, 7, 4, 1]), torch.arange(bank.size).flip(0)):
        _assert_same(bank.initial_state(index), Simulator(select(scenarios, index), cfg).reset())
