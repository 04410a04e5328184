"""`ecd rollout`: simulate one scenario in closed loop with a planner and render it (GIF or PNG)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.episodes.settings import resolve_planner
from pipeline.store.loader import ScenarioStore
from pipeline.viz.rollout_frames import render_rollout
from sim.choices import Agents, Dynamics, IdmMode, Protocol
from sim.closed_loop import episode_flags, rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.idm import IdmParams


@dataclass(frozen=True)
class RolloutConfig:
    store: Path
    out: Path  # .gif (animation) or .png (4 frames, 2 x 2)
    split: str = "val"
    scenario: str | None = None  # default: the split's first
    planner: str = "expert"  # a reference planner or a checkpoint directory
    dynamics: Dynamics | None = None  # default: the planner's own
    agents: Agents = Agents.LOG
    idm: IdmMode = IdmMode.WAYMAX  # reactive agents' conventions
    protocol: Protocol = Protocol.FULL_EPISODE  # full-episode: all 80 steps; end-at-arrival: stop at arrival
    view: float = 45.0  # half-width of the window around the SDC [m]
    every: int = 2  # GIF: draw every n-th step
    dpi: int = 80
    device: str = "cpu"


def run(cfg: RolloutConfig) -> tuple[Path, dict]:
    """Returns the picture's path and the episode's flags."""
    planner = resolve_planner(cfg.planner, cfg.dynamics)
    reader = ScenarioStore(cfg.store)
    sid = cfg.scenario or reader.ids(cfg.split)[0]
    sc = reader.load(cfg.split, [sid], device=cfg.device)
    sim_cfg = SimConfig(dynamics=planner.dynamics, agents=cfg.agents, idm=IdmParams.for_mode(cfg.idm),
                        end_on_arrival=Protocol.parse(cfg.protocol).end_on_arrival)  # fmt: skip
    result = rollout(Simulator(sc, sim_cfg), planner, record=True)
    flags = {k: v[0].item() for k, v in episode_flags(result.final).items()}
    title = f"{sid}  {planner.name} ({planner.dynamics}, {cfg.agents} agents)"
    path = render_rollout(sc, result, 0, cfg.out, title=title, every=cfg.every, view=cfg.view,
                          dpi=cfg.dpi)  # fmt: skip
    return path, flags


def report(path: Path, flags: dict) -> str:
    summary = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in flags.items())
    return f"wrote {path}: {summary}"
