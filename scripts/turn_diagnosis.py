"""Why the learned planners fail the turns (issue 39): the diagnosis experiments, one JSON out.

    .venv/bin/python scripts/turn_diagnosis.py STORE OUT.json [CHECKPOINT ...] [--train-limit N]

A. Recovery: the reference path followers with their actions perturbed by AR(1) noise of the
   size of the learned planner's open-loop error, log replay, per intention: the one-step expert
   (restores the logged heading, never the position) against the corrective tracker (sim/tracker.py,
   returns to the path). If the noisy expert fails the turns as IL does and the noisy tracker does
   not, what the turns need is recovery, not a more accurate action on the log.
B. Open loop: each checkpoint's action error on the logged states (token shards of train and
   val), per intention: mean |error| of each action dimension.
C. Closed loop: each checkpoint driven on val (log replay); per intention the SDC's lateral
   error from its logged path over the episode, and its action error against the tracker's
   corrective label on the states it visits (against B's error on the log's states: the
   covariate shift).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.checkpoint import load_model
from model.network import compact
from model.planner import LearnedPlanner
from pipeline.store.loader import ScenarioStore
from pipeline.tokens.shards import load_shards
from sim.choices import Dynamics
from sim.config import SimConfig
from sim.env import Simulator
from sim.intention import INTENTIONS, sdc_intention
from sim.planners import ExpertPlanner
from sim.tracker import TrackerPlanner, lateral_error, tracker_action

BATCH = 100


class NoisyPlanner:
    """A planner whose actions get AR(1) Gaussian noise: n_t = rho·n_(t-1) + sqrt(1-rho²)·sigma·N(0, 1)."""

    def __init__(self, base, sigma: tuple[float, float], rho: float, seed: int) -> None:
        self.base, self.sigma, self.rho = base, torch.tensor(sigma), rho
        self.name, self.dynamics = f"{base.name}+noise", base.dynamics
        self.gen = torch.Generator().manual_seed(seed)
        self.noise = None

    def act(self, sim, state):
        a = self.base.act(sim, state)
        draw = torch.randn(a.shape, generator=self.gen, dtype=a.dtype) * self.sigma.to(a.dtype)
        self.noise = draw if self.noise is None else self.rho * self.noise + (1 - self.rho**2) ** 0.5 * draw
        return a + self.noise


def intentions_of(reader: ScenarioStore, split: str, ids: list[str]) -> dict[str, str]:
    out = {}
    for batch in reader.batches(split, BATCH, ids=ids):
        out.update(zip(batch.scenario_id, (INTENTIONS[int(c)] for c in sdc_intention(batch)), strict=True))
    return out


def drive(reader, split, ids, planner, label=None):
    """Per-episode dict rows of one closed-loop pass (log replay, full episodes, bicycle), with the
    lateral error per step and, when `label`, the action error against the tracker's label."""
    cfg = SimConfig(dynamics=planner.dynamics, agents="log", end_on_arrival=False)
    rows = []
    for batch in reader.batches(split, BATCH, ids=ids):
        sim = Simulator(batch, cfg)
        state = sim.reset()
        intent = [INTENTIONS[int(c)] for c in sdc_intention(batch)]
        lat, signed, err, alive = [], [], [], []
        for _ in range(sim.config.last_step - sim.config.first_step):
            e, _ = lateral_error(sim, state)
            action = planner.act(sim, state)
            if label is not None:
                err.append((action - tracker_action(sim, state, planner.dynamics)).abs())
            lat.append(e.abs())
            signed.append(e)
            alive.append(~state.offroad)  # lateral error counted until the first offroad
            state, _ = sim.step(state, action)
        lat_t, alive_t = torch.stack(lat, 1), torch.stack(alive, 1)  # (B, S)
        # the signed lateral error at the first offroad step (left of the path > 0), or at the end
        first = (~alive_t).long().argmax(1) - 1
        first = torch.where(state.offroad, first.clamp(min=0), torch.full_like(first, lat_t.shape[1] - 1))
        at_fail = torch.stack(signed, 1)[sim.bidx, first]
        for b, sid in enumerate(batch.scenario_id):
            row = {"scenario_id": sid, "intention": intent[b], "offroad": bool(state.offroad[b]),
                   "collision": bool(state.collision[b]), "lat_max": float(lat_t[b][alive_t[b]].max()),
                   "lat_mean": float(lat_t[b][alive_t[b]].mean()),
                   "left_at_offroad": float(at_fail[b] > 0) if bool(state.offroad[b]) else float("nan")}  # fmt: skip
            if err:
                e_t = torch.stack(err, 1)[b][alive_t[b]]  # (S', d) before the first offroad
                row["visited_abs_err"] = e_t.mean(0).tolist()
            rows.append(row)
    return rows


def per_intention(rows: list[dict], keys: list[str]) -> dict:
    groups = defaultdict(list)
    for r in rows:
        groups[r["intention"]].append(r)
        groups["all"].append(r)
    out = {}
    for name, members in sorted(groups.items()):
        out[name] = {"n": len(members)}
        for k in keys:
            vals = np.array([m[k] for m in members if k in m], dtype=float)
            out[name][k] = np.nanmean(vals, 0).round(4).tolist() if len(vals) and not np.isnan(vals).all() else None
    return out


def open_loop(checkpoint: Path, tokens: Path, intents: dict[str, str]) -> dict:
    model, layout, _ = load_model(checkpoint)
    model.eval()
    shards = load_shards(tokens, ids=set(intents))
    errs = []
    with torch.no_grad():
        for i in range(0, shards.tokens.shape[0], 4096):
            values, mask = compact(shards.tokens[i : i + 4096], shards.mask[i : i + 4096], layout)
            errs.append((model.act(values, mask) - shards.action[i : i + 4096]).abs())
    err = torch.cat(errs).numpy()
    label = np.array([intents[s] for s in shards.scenario_id])
    out = {"all": {"n": len(err), "abs_err": err.mean(0).round(5).tolist()}}
    for name in sorted(set(label)):
        pick = label == name
        out[name] = {"n": int(pick.sum()), "abs_err": err[pick].mean(0).round(5).tolist(),
                     "label_abs": np.abs(shards.action.numpy()[pick]).mean(0).round(5).tolist()}  # fmt: skip
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("store", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("checkpoints", type=Path, nargs="*")
    ap.add_argument("--train-limit", type=int, default=400)
    ap.add_argument("--sigma", type=float, nargs=2, default=(0.5, 0.02), help="noise (a [m/s²], κ [1/m])")
    ap.add_argument("--rho", type=float, default=0.9)
    ap.add_argument("--skip-recovery", action="store_true", help="leave part A out")
    args = ap.parse_args()
    torch.set_grad_enabled(False)
    reader = ScenarioStore(args.store)
    val_ids = reader.ids("val")
    train_ids = reader.ids("train")[: args.train_limit]
    intents = intentions_of(reader, "val", val_ids) | intentions_of(reader, "train", train_ids)
    result: dict = {"store": str(args.store), "sigma": list(args.sigma), "rho": args.rho, "recovery": {}}
    keys = ["offroad", "collision", "lat_max", "lat_mean", "left_at_offroad"]
    references = (
        () if args.skip_recovery else (("expert", ExpertPlanner(Dynamics.BICYCLE)), ("tracker", TrackerPlanner()))
    )
    for name, base in references:
        result["recovery"][name] = per_intention(drive(reader, "val", val_ids, base), keys)
        for seed in (0, 1):
            noisy = NoisyPlanner(base, tuple(args.sigma), args.rho, seed)
            result["recovery"][f"{name}+noise-s{seed}"] = per_intention(drive(reader, "val", val_ids, noisy), keys)
        print(name, json.dumps({k: v["offroad"] for k, v in result["recovery"][f"{name}+noise-s0"].items()}))
    result["checkpoints"] = {}
    for ck in args.checkpoints:
        planner = LearnedPlanner.load(ck)
        entry = {"open_loop": {}}
        for split in ("train", "val"):  # the log's own rows, in the checkpoint's layout (ecd tokenise makes them)
            tokens = (
                args.store / "tokens" / f"{split}-{planner.dynamics}{'' if planner.layout.name == 'paper' else '-path'}"
            )
            ol = open_loop(ck, tokens, intents)
            entry["open_loop"][split] = ol
        rows = drive(reader, "val", val_ids, planner, label=True)
        entry["closed_loop"] = per_intention(rows, [*keys, "visited_abs_err"])
        result["checkpoints"][str(ck)] = entry
        print(ck, json.dumps({k: (v["offroad"], v["visited_abs_err"]) for k, v in entry["closed_loop"].items()}))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
