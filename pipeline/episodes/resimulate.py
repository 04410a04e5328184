"""Episodes of an `ecd eval` run simulated again, one batch per (planner, dynamics, agents, setting):
deterministic (the same planner, dynamics, agents and shift give the same episode) and checked
against the run's collision and offroad flags. `ecd render episodes` (pipeline/render.py) draws
them; `ecd report --mode failures` draws its frames of them (pipeline/viz/failure_frames.py).

The store and the checkpoints the eval recorded are found from any working directory and after the
folders were moved together (`locate`): a recorded path that is not there (relative to the cwd of
the eval) is looked for relative to the eval folder's own location.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow.parquet as pq

from model.checkpoint import is_checkpoint, read_config
from model.planner import checkpoint_planner_name
from pipeline.episodes.settings import Setting, make_setting, resolve_planner
from pipeline.store.loader import ScenarioStore, store_hash
from pipeline.util.input_error import InputError
from sim.choices import Protocol
from sim.closed_loop import Rollout, rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.errors import UserError
from sim.idm import IdmParams
from sim.planners import REFERENCE_PLANNERS, Planner
from sim.scenario import Scenario
from sim.shift import ShiftConfig


def locate(recorded: str | Path, near: Path, fits: Callable[[Path], bool], exists: Callable[[Path], bool]) -> Path:
    """Where the folder an eval recorded as `recorded` (absolute, or relative to the cwd of the
    eval) is now: itself when it `fits`; else, for each folder from `near` (the eval folder) up,
    nearest first, that folder joined with the recorded path's trailing parts, longest first (so
    runs/quickstart/store of an eval in runs/quickstart/eval/log is found as ../../store of it,
    wherever the tree is and whatever the cwd). The first that `fits` (the very folder the eval
    used: its manifest's hash, its run name), else the first that `exists` (the right kind of
    folder), else `recorded` itself (whose reader then names it)."""
    path = Path(recorded)
    parts = path.parts[1:] if path.is_absolute() else path.parts
    near = Path(near).resolve()
    candidates = [path] + [base.joinpath(*parts[k:]) for base in (near, *near.parents) for k in range(len(parts))]
    seen = [c for c in candidates if c.exists()]
    return next((c for c in seen if fits(c)), next((c for c in seen if exists(c)), path))


def store_of(config: dict, run_dir: Path) -> Path:
    recorded = config.get("store_manifest_sha256")

    def fits(p: Path) -> bool:
        return (p / "manifest.json").is_file() and (recorded is None or store_hash(p) == recorded)

    return locate(config["store"], run_dir, fits, lambda p: (p / "manifest.json").is_file())


def planner_of(spec: str, label: str, run_dir: Path) -> str:
    """The planner spec of a run's episodes with its checkpoint located (reference planners as they are)."""
    if spec in REFERENCE_PLANNERS:
        return spec

    def fits(p: Path) -> bool:  # the checkpoint whose planner name (LearnedPlanner.load) the episodes carry
        if not is_checkpoint(p):
            return False
        try:
            config = read_config(p)
        except UserError:
            return False
        return checkpoint_planner_name(p, config) == label

    return str(locate(spec, run_dir, fits, is_checkpoint))


@dataclass(frozen=True)
class Resimulated:
    """One (planner, dynamics, agents, setting) group of a run's episodes, simulated again: the episode
    rows (`members`, in batch order), their scenarios, the rollout (recorded) and the planner that drove it."""

    members: list[dict]
    scenario: Scenario
    result: Rollout
    planner: Planner
    setting: Setting


def read_run(run_dir: Path) -> tuple[dict, list[dict]]:
    """An `ecd eval` output directory's config.json and episode rows (InputError when it is not one)."""
    run_dir = Path(run_dir)
    cfg_path, ep_path = run_dir / "config.json", run_dir / "episodes.parquet"
    if not cfg_path.is_file() or not ep_path.is_file():
        raise InputError(f"{run_dir}: not an ecd eval output directory (needs config.json and episodes.parquet)")
    return json.loads(cfg_path.read_text()), pq.read_table(ep_path).to_pylist()


def resimulate(
    run_dir: Path,
    config: dict,
    rows: list[dict],
    device: str = "cpu",
    wrap: Callable[[Planner, list[dict]], Planner] | None = None,
) -> Iterator[Resimulated]:
    """Simulate the episodes `rows` of the run in `run_dir` (its `config`, from `read_run`) again, one batch
    per (planner, dynamics, agents, setting), checked to reproduce each episode's collision and offroad
    flags (deterministic: the same planner, dynamics, agents and shift give the same episode). `wrap`
    (planner, the batch's rows) -> the planner that acts instead (one that acts the same, e.g. to look on)."""
    run_dir = Path(run_dir)
    reader = ScenarioStore(store_of(config, run_dir))
    if any(p.get("sample_seed") is not None for p in config.get("planners", [])):
        raise InputError(f"{run_dir}: episodes of a sampled policy (ecd eval --sample) cannot be re-simulated one "
                         "by one (the draws follow the batches); render the evaluation without --sample")  # fmt: skip
    if config.get("reward"):
        raise InputError(f"{run_dir}: an evaluation with --reward ends episodes as training does; render one without")
    if "idm" not in config or "protocol" not in config or any("planner_spec" not in r for r in rows):
        raise InputError(f"{run_dir}: an evaluation of an older ecd (no IDM, protocol or planner_spec record); "
                         f"run `ecd migrate {run_dir}` first")  # fmt: skip
    idm, protocol = IdmParams(**config["idm"]), Protocol.parse(config["protocol"])
    extra = {
        (s["agents"], s["mode"], s["max_xy"], round(s["max_yaw_deg"], 6), s["seed"]): s for s in config["settings"]
    }
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["planner"], r["dynamics"], r["agents"], r["setting"]), []).append(r)
    for (planner_name, dynamics, agents, _), members in groups.items():
        first = members[0]
        setting = make_setting(agents, first["shift_mode"], first["max_xy"], first["max_yaw_deg"], first["seed"])
        key = (
            agents,
            setting.shift.mode,
            setting.shift.max_xy,
            round(math.degrees(setting.shift.max_yaw), 6),
            first["seed"],
        )
        if key in extra:  # the run's own sigma and retries
            s = extra[key]
            setting = Setting(agents, ShiftConfig(
                mode=setting.shift.mode, max_xy=setting.shift.max_xy, max_yaw=setting.shift.max_yaw, seed=first["seed"],
                sigma_fraction=s["sigma_fraction"], max_retries=s["max_retries"],
            ))  # fmt: skip
        spec = first["planner_spec"]
        planner = resolve_planner(planner_of(spec, planner_name, run_dir), dynamics)
        sc = reader.load(config["split"], [m["scenario_id"] for m in members], device=device)
        sim_cfg = SimConfig(dynamics=dynamics, agents=agents, shift=setting.shift, idm=idm,
                            end_on_arrival=protocol.end_on_arrival)  # fmt: skip
        acting = planner if wrap is None else wrap(planner, members)
        result = rollout(Simulator(sc, sim_cfg), acting, record=True)
        for b, m in enumerate(members):
            if bool(result.final.collision[b]) != m["collision"] or bool(result.final.offroad[b]) != m["offroad"]:
                raise RuntimeError(f"re-simulating {m['scenario_id']} does not reproduce the run's episode")
        yield Resimulated(members, sc, result, acting, setting)
