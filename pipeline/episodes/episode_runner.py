"""Closed-loop episodes: roll a planner out over scenarios of a store split in batches, one row per
episode; a trainer's closed-loop validation."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import torch

from model.planner import LearnedPlanner
from pipeline.episodes.settings import Setting
from pipeline.episodes.tables import summarize
from pipeline.store.loader import ScenarioStore
from pipeline.store.subset import subset_ids
from pipeline.util.trainer_shared import rng_states, set_rng_states
from sim.choices import Agents, IdmMode, Protocol, RewardForm
from sim.closed_loop import episode_flags, rollout
from sim.config import SimConfig
from sim.env import Simulator
from sim.idm import IdmParams
from sim.intention import INTENTIONS, sdc_intention
from sim.planners import Planner
from sim.reward import RewardConfig, ends_at_failure
from sim.shift import ShiftConfig


def run_episodes(
    reader: ScenarioStore,
    split: str,
    ids: list[str],
    planner: Planner,
    setting: Setting,
    batch_size: int,
    device: str,
    progress: Callable[[int], None] | None = None,
    planner_spec: str | None = None,
    idm: IdmParams | None = None,
    protocol: Protocol = Protocol.FULL_EPISODE,
    reward: RewardForm | None = None,
) -> pa.Table:
    """Roll out every scenario of `ids` once; one row per episode. planner_spec: how the planner
    was named (a reference name or a checkpoint path), kept so episodes can be re-simulated.
    reward: the `reward` column is the return under this form with its training episode ends (a
    failure ends bounded's and carl's episodes, sim/reward.py), so the other columns are those of
    such episodes; None: the default reward over the evaluation's episodes."""
    protocol = Protocol.parse(protocol)
    form = {}  # the default reward over full episodes, or the form's reward with its training episode ends
    if reward is not None:
        ends = ends_at_failure(reward)
        form = {"reward": RewardConfig(form=reward), "end_on_collision": ends, "end_on_offroad": ends}
    cfg = SimConfig(
        dynamics=planner.dynamics, agents=setting.agents, shift=setting.shift, idm=idm or IdmParams(),
        end_on_arrival=protocol.end_on_arrival, **form,
    )  # fmt: skip
    cols: dict[str, list] = {}
    for batch in reader.batches(split, batch_size, device=device, ids=ids):
        sim = Simulator(batch, cfg)
        result = rollout(sim, planner)
        flags = {k: v.cpu().numpy() for k, v in episode_flags(result.final).items()}
        shift = result.final.shift.cpu().numpy()
        part = {
            "scenario_id": list(batch.scenario_id),
            "protocol": [str(protocol)] * batch.batch_size,
            "intention": [INTENTIONS[int(c)] for c in sdc_intention(batch).cpu()],
            "planner": [planner.name] * batch.batch_size,
            "planner_spec": [planner_spec or planner.name] * batch.batch_size,
            "dynamics": [str(planner.dynamics)] * batch.batch_size,
            "agents": [str(setting.agents)] * batch.batch_size,
            "shift_mode": [setting.shift.mode if setting.shift.active else "none"] * batch.batch_size,
            "max_xy": [setting.shift.max_xy] * batch.batch_size,
            "max_yaw_deg": [round(math.degrees(setting.shift.max_yaw), 9)] * batch.batch_size,
            "seed": [setting.shift.seed] * batch.batch_size,
            "setting": [setting.slug] * batch.batch_size,
            "shift_dx": shift[:, 0].tolist(),
            "shift_dy": shift[:, 1].tolist(),
            "shift_dyaw": shift[:, 2].tolist(),
            "shift_draw": result.final.shift_draw.cpu().tolist(),
            **{k: v.tolist() for k, v in flags.items()},
        }
        for k, v in part.items():
            cols.setdefault(k, []).extend(v)
        if progress:
            progress(batch.batch_size)
    return pa.table(cols)


def validate(
    model,
    layout,
    store: Path,
    split: str,
    limit: int | None,
    agents: Agents,
    idm: IdmMode,
    protocol: Protocol,
    device,
    name: str,
    subset: Path | None = None,
) -> dict:
    """A trainer's closed-loop validation: the model's acting head on the first `limit` scenarios
    of `split` (all when None), or of a subset manifest of it (`subset`: e.g. held-out training
    scenarios), unshifted; the protocol's metrics rounded to 4 digits, episodes. Outside the
    training RNG: validation draws nothing, but the trainer's streams come back exactly as they were."""
    reader = ScenarioStore(store)
    ids = subset_ids(reader.ids(split), subset, split, store)
    ids = ids[:limit] if limit else ids
    rng = rng_states(torch.device(device))
    table = run_episodes(reader, split, ids, LearnedPlanner(model, layout, name), Setting(agents, ShiftConfig()), 64,
                         str(device), idm=IdmParams.for_mode(idm), protocol=protocol)  # fmt: skip
    set_rng_states(rng, torch.device(device))
    return {m: round(e.value, 4) for m, e in summarize(table, protocol).items()} | {"episodes": table.num_rows}
