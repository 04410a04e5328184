"""What an evaluation runs: settings (agents and one Ego-Shift), planner specs, and the names of
their runs (folders, summary-row identities)."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from model.checkpoint import is_checkpoint
from model.planner import LearnedPlanner
from pipeline.util.input_error import InputError
from sim.choices import Agents, Dynamics, Protocol, ShiftMode
from sim.planners import REFERENCE_PLANNERS, Planner, make_planner
from sim.shift import ShiftConfig


@dataclass(frozen=True)
class Setting:
    agents: Agents
    shift: ShiftConfig

    @property
    def label(self) -> str:
        return f"{self.agents} agents, shift {self.shift.label}"

    @property
    def slug(self) -> str:
        s = self.shift
        if not s.active:
            return f"{self.agents}__none"
        return f"{self.agents}__{s.mode}-xy{s.max_xy:g}-yaw{math.degrees(s.max_yaw):g}-seed{s.seed}"


@dataclass(frozen=True)
class PlannerSpec:
    name: str  # a reference planner's name or a checkpoint directory
    dynamics: Dynamics
    label: str | None = None  # how tables name it (the planner's own name); default: name
    sample_seed: int | None = None  # a checkpoint's Beta policy sampled with this seed (None: its mean)
    sample_std: tuple[float, ...] | None = None  # an IL checkpoint sampled as PPO's il-mean start at this spread

    @property
    def display(self) -> str:
        return self.label or self.name

    @property
    def slug(self) -> str:
        label = self.name if self.name in REFERENCE_PLANNERS else "ckpt-" + re.sub(r"[^A-Za-z0-9._-]+", "_", self.name)
        sampled = "" if self.sample_seed is None else f"-sampled{self.sample_seed}"
        if self.sample_std is not None:
            sampled += "-std" + "_".join(f"{v:g}" for v in self.sample_std)
        return f"{label}-{self.dynamics}{sampled}"


def make_setting(agents: Agents | str, mode: ShiftMode | str, xy: float, yaw_deg: float, seed: int) -> Setting:
    """A setting whose unused magnitudes are 0 (so `none` and `axis` runs never show a yaw)."""
    agents, mode = Agents.parse(agents), ShiftMode.parse(mode)
    xy = xy if mode in (ShiftMode.AXIS, ShiftMode.BOTH) else 0.0
    yaw_deg = yaw_deg if mode in (ShiftMode.YAW, ShiftMode.BOTH) else 0.0
    if mode is not ShiftMode.NONE and xy == 0 and yaw_deg == 0:
        mode = ShiftMode.NONE
    return Setting(agents, ShiftConfig(mode=mode, max_xy=xy, max_yaw=math.radians(yaw_deg), seed=seed))


def _setting_for(agents: Agents | str, xy: float, yaw_deg: float, seed: int) -> Setting:
    if xy == 0 and yaw_deg == 0:
        mode = ShiftMode.NONE
    else:
        mode = ShiftMode.AXIS if yaw_deg == 0 else ShiftMode.YAW if xy == 0 else ShiftMode.BOTH
    return make_setting(agents, mode, xy, yaw_deg, seed)


def sweep_settings(agents: Agents | str, xy: Sequence[float], yaw_deg: Sequence[float], seed: int) -> list[Setting]:
    """The grid max yaw x max xy (paper: {0, 4, 8, 15, 20} deg x {0..5} m)."""
    return [_setting_for(agents, x, y, seed) for y in yaw_deg for x in xy]


def resolve_planner(
    name: str,
    dynamics: Dynamics | str | None = None,
    sample_seed: int | None = None,
    sample_std: tuple[float, ...] | None = None,
) -> Planner:
    """A reference planner by name, or a trained checkpoint directory (sampled: model/planner.py)."""
    if name in REFERENCE_PLANNERS:
        if sample_seed is not None:
            raise InputError(f"--sample: {name} is deterministic; only checkpoints have a policy to sample")
        return make_planner(name, dynamics)
    if is_checkpoint(name):
        return LearnedPlanner.load(Path(name), dynamics, sample_seed=sample_seed, init_std=sample_std)
    if Path(name).exists():
        raise InputError(f"{name}: not a checkpoint (needs config.json and model.pt)")
    return make_planner(name, dynamics)  # the unknown-planner error


RUN_IDENTITY = ("planner", "dynamics", "agents", "shift", "max_xy", "max_yaw_deg", "seed", "protocol")


def run_identity(planner: PlannerSpec, setting: Setting, protocol: Protocol) -> dict:
    """The fields of a summary row that name its run (RUN_IDENTITY, in that order)."""
    s = setting.shift
    return {
        "planner": planner.display, "dynamics": str(planner.dynamics), "agents": str(setting.agents),
        "shift": s.mode if s.active else "none", "max_xy": s.max_xy, "max_yaw_deg": round(math.degrees(s.max_yaw), 9),
        "seed": s.seed, "protocol": str(protocol),
    }  # fmt: skip


def run_key(spec: PlannerSpec, setting: Setting) -> str:
    """The folder OUT/runs/KEY/ of one (planner, setting)."""
    return f"{spec.slug}__{setting.slug}"
