"""`ecd render scenes|grid|episodes`: pictures of stored scenarios and of evaluated episodes.

- scenes: one PNG per chosen scenario (roadgraph by type, agent boxes, SDC path; pipeline/viz/scene_picture.py)
- grid: one PNG with a panel per group of scenario ids (default: the first scenario of each
  synthetic network family)
- episodes: re-simulate chosen episodes of an `ecd eval` output and animate them (GIF) or draw
  4 frames (PNG); re-simulation (pipeline/episodes/resimulate.py) is deterministic and checked
  against the run's flags. The store and checkpoints the eval recorded are found from any working
  directory and after the folders were moved together (`locate`): a recorded path that is not
  there (relative to the cwd of the eval) is looked for relative to the eval folder's own location.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from pipeline.episodes.resimulate import read_run, resimulate
from pipeline.store.loader import ScenarioStore
from pipeline.util.input_error import InputError
from pipeline.util.stage_choices import Format, Mode
from pipeline.viz.rollout_frames import render_rollout
from pipeline.viz.scene_picture import png_name, render_grid_png, render_store
from sim.scenario import CURRENT_STEP

DEFAULT_GROUP = r"^synth-[a-z]+-([a-z]+)-"  # synthetic ids: synth-<split>-<family>-...


@dataclass(frozen=True)
class RenderConfig:
    mode: Mode
    source: Path  # a store (scenes, grid) or an `ecd eval` output directory (episodes)
    out: Path  # a directory (scenes, episodes) or a PNG file (grid)
    split: str = "val"
    ids: tuple[str, ...] = ()  # chosen scenario ids (default: all)
    match: str | None = None  # scenes: regular expression the id must contain
    limit: int | None = None
    t: int = CURRENT_STEP  # scenes, grid: the step drawn
    view: float = 60.0  # scenes, grid: half-width of the window around the SDC [m]; 0 = whole map
    group: str = DEFAULT_GROUP  # grid: regex whose first group names a panel
    failed: bool = False  # episodes: only those with a collision or offroad
    planner: str | None = None  # episodes: only this planner's (its name, or the run name of a checkpoint)
    format: Format = Format.GIF
    device: str = "cpu"


def run(cfg: RenderConfig) -> list[Path]:
    """Write the pictures; returns their paths."""
    ids = list(cfg.ids) or None
    if cfg.mode is Mode.EPISODES:
        return render_episodes(cfg.source, cfg.out, ids, cfg.failed, cfg.limit, cfg.format, cfg.device, cfg.planner)
    if cfg.mode is Mode.SCENES:
        return render_store(cfg.source, cfg.split, cfg.out, ids=ids, match=cfg.match, limit=cfg.limit, t=cfg.t,
                            view=cfg.view or None)  # fmt: skip
    return [render_grid(cfg.source, cfg.split, cfg.out, ids, cfg.group, cfg.t, cfg.view or None)]


def render_grid(store: Path, split: str, out: Path, ids: list[str] | None, group: str, t: int, view) -> Path:
    """One PNG, a panel for the first scenario of each group (the regex's first group)."""
    try:
        pattern = re.compile(group)
    except re.error as exc:
        raise InputError(f"--group is not a valid regular expression: {exc}") from None
    reader = ScenarioStore(store)
    firsts: dict[str, str] = {}
    for sid in ids or reader.ids(split):
        m = pattern.search(sid)
        if m and m.groups() and m.group(1) not in firsts:
            firsts[m.group(1)] = sid
    if not firsts:
        raise InputError(f"no scenario id of split '{split}' matches --group {group!r}")
    batch = reader.load(split, list(firsts.values()))
    panels = [(batch, b, f"{name}: {sid}") for b, (name, sid) in enumerate(firsts.items())]
    return render_grid_png(panels, out, t=t, view=view)


def render_episodes(
    run_dir: Path,
    out_dir: Path,
    ids: list[str] | None,
    failed: bool,
    limit: int | None,
    fmt: Format | str,
    device: str = "cpu",
    planner: str | None = None,
) -> list[Path]:
    """Re-simulate chosen episodes of an `ecd eval` output directory and render each (deterministic:
    the same planner, dynamics, agents and shift give the same episode)."""
    run_dir = Path(run_dir)
    fmt = Format(fmt)
    config, rows = read_run(run_dir)
    if planner is not None:  # "ppo" matches "ppo-bicycle:ppo" (a checkpoint's run name) and a reference name
        names = sorted({r["planner"] for r in rows})
        rows = [r for r in rows if planner in (r["planner"], r["planner"].split(":", 1)[-1])]
        if not rows:
            raise InputError(f"{run_dir}: no episodes of planner {planner!r} (planners: {', '.join(names)})")
    if ids:
        known = {r["scenario_id"] for r in rows}
        missing = [i for i in ids if i not in known]
        if missing:
            raise InputError(f"{run_dir}: no episode of scenario {missing[0]!r}")
        rows = [r for r in rows if r["scenario_id"] in ids]
    if failed:
        rows = [r for r in rows if r["collision"] or r["offroad"]]
    rows = rows[:limit] if limit is not None else rows
    paths: list[Path] = []
    out_dir = Path(out_dir)
    for group in resimulate(run_dir, config, rows, device):
        for b, m in enumerate(group.members):
            planner_name, dynamics = m["planner"], m["dynamics"]
            name = f"{png_name(m['scenario_id'])}__{planner_name}-{dynamics}__{m['setting']}.{fmt.value}"
            title = f"{m['scenario_id']}  {planner_name} ({dynamics}), {group.setting.label}"
            paths.append(render_rollout(group.scenario, group.result, b, out_dir / name, title=title))
    return paths
