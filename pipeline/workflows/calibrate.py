"""The quickstart's calibration: this machine's speed at each kind of work the pipeline does,
measured in its first seconds, so that `ecd quickstart` can size its stages for its budget here
(pipeline/workflows/quickstart.py) rather than on the reference machine the cost model was
measured on (pipeline/workflows/costs.py).

The work is fixed, so that the same measurement on the reference machine gives the reference
rates (`costs.CALIBRATION_REFERENCE`) and measured / reference is this machine's speed per kind:

    ingest   `ecd ingest` (in process) of CAL_TRAIN + CAL_VAL scenarios                    host CPU
    il       optimiser steps of `ecd train il` (tiny, bicycle, batch 128) on their tokens  model
    ppo      PPO iterations of `ecd train ppo` (tiny, the quickstart's envs) end to end    PPO
    eval     closed-loop episodes of the IL model with reactive agents (validation)       simulator

Each runs the stage's own code (train_il.run, train_ppo.run from an IL checkpoint of the
preset's size, the trainers' validation): the rates come from the median interval between the
trainers' progress calls (between validation runs) after a first, untimed step. The scenarios are
procedural (a curved multi-lane road with vehicles in their lanes, made in milliseconds; SUMO,
which makes the real data, needs tens of seconds for one network), of the real data's size: 128
object slots, ~20 vehicles, ~10,000 roadgraph points. Everything is written under a temporary
folder and removed (the trainers' writer locks on it are let go when the command ends, as every
stage's are).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pipeline.util.input_error import InputError

CAL_TRAIN, CAL_VAL = 16, 8  # procedural scenarios (16 x 80 IL samples: 10 batches of 128, all in the first epoch)
IL_STEPS = 8  # optimiser steps; the first is not timed
PPO_ITERATIONS = 4  # the first is not timed
EVAL_REPEATS = 3  # closed-loop runs of the CAL_VAL validation scenarios after a warm-up
# On a busy machine a measurement stops after this many seconds (of its timed part), with what it has:
# the calibration stays short there too, and a single slow step is still a measurement
MAX_S = {"il": 8.0, "ppo": 12.0, "eval": 6.0}
IL_BATCH = 128  # the quickstart's
ROLLOUT_STEPS = 10  # steps per env per iteration (tiny: 20; the rate per env-step is the same, in half the time)


class CalibrationError(InputError):
    """A calibration step failed: one line naming the step."""


@dataclass(frozen=True)
class Calibration:
    """Rates measured on this machine and device by `calibrate` (what quickstart.json records)."""

    device: str
    ingest_scenarios: float  # scenarios/s of `ecd ingest`
    il_samples: float  # IL training samples/s (optimiser steps of batch 128)
    ppo_env_steps: float  # PPO env-steps/s end to end (rollout + update)
    eval_episodes: float  # closed-loop episodes/s (reactive agents, full episodes)
    ppo_envs: int  # the env count PPO was measured at
    seconds: float  # the calibration's own wall time (it counts against the budget)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Calibration:
        try:
            c = cls(**{k: d[k] for k in cls.__dataclass_fields__})
        except (KeyError, TypeError) as exc:
            raise InputError(f"quickstart.json: unreadable calibration record ({exc})") from None
        c.check()
        return c

    def rates(self) -> dict[str, float]:
        return {"ingest_scenarios": self.ingest_scenarios, "il_samples": self.il_samples,
                "ppo_env_steps": self.ppo_env_steps, "eval_episodes": self.eval_episodes}  # fmt: skip

    def check(self) -> None:
        for name, value in self.rates().items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise CalibrationError(f"calibration: measured {name} rate {value!r} is not a positive number")

    def describe(self) -> str:
        return (f"ingest {self.ingest_scenarios:.1f} scenarios/s, IL {self.il_samples:,.0f} samples/s, PPO "
                f"{self.ppo_env_steps:,.0f} env-steps/s at {self.ppo_envs} envs, eval {self.eval_episodes:.1f} "
                f"episodes/s ({self.device})")  # fmt: skip


def _sig(x: float) -> float:
    """Four significant digits: what is recorded is what is planned with, on the first run and on a resume."""
    return float(f"{x:.4g}")


# The procedural scenarios' road (pipeline/synth/procedural.py RoadShape): of the real data's size (128 object
# slots, ~20 vehicles, ~10,000 roadgraph points)
CAL_ROAD = {"lanes_low": 3, "lanes_high": 5, "max_curvature": 1 / 300, "road_length": 700.0, "objects_low": 14,
            "objects_high": 27, "car_share": None}  # fmt: skip


# --------------------------------------------------------------------------- the measurements
class _Clock:
    """A trainer's progress callback that records when each step (iteration) ended."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.times: list[float] = []

    def __call__(self, label: str, done: int, total: int) -> None:
        self.times.append(time.perf_counter())

    def per_step(self, what: str) -> float:
        """Seconds per step after the first (untimed) one: the median, which one step slowed by
        another process does not move (a machine busy throughout is measured busy). A single step
        (a machine so busy that its time ran out): that step with the start-up before it."""
        if not self.times:
            raise CalibrationError(f"calibration: {what} reported no step")
        if len(self.times) == 1:
            return self.times[0] - self.start
        return float(np.median(np.diff(self.times)))


def _ingest(root: Path) -> tuple[Path, float]:
    from pipeline.store.ingest_jobs import IngestConfig
    from pipeline.store.ingest_jobs import run as ingest
    from pipeline.synth.procedural import RoadShape, write_scenarios

    data, road = root / "data", RoadShape(**CAL_ROAD)
    sources = {"train": write_scenarios(data / "train.tfrecord", CAL_TRAIN, 1, "cal-train", shape=road),
               "val": write_scenarios(data / "val.tfrecord", CAL_VAL, 2, "cal-val", shape=road)}  # fmt: skip
    store = root / "store"
    start = time.perf_counter()
    for split, path in sources.items():
        ingest(IngestConfig(sources=(str(path),), out=store, split=split), workers=1)  # a pool's start-up: seconds
    return store, (CAL_TRAIN + CAL_VAL) / (time.perf_counter() - start)


def _il(store: Path, root: Path, device: str) -> tuple[Path, float]:
    from pipeline import train_il
    from pipeline.tokens.shards import default_token_dir, write_tokens
    from pipeline.training.il_config import ILConfig, RunControl
    from sim.choices import Dynamics

    write_tokens(store, "train", Dynamics.BICYCLE, None, default_token_dir(store, "train", Dynamics.BICYCLE, None))
    cfg = ILConfig(Dynamics.BICYCLE, "tiny", lr=5e-4, epochs=1, batch_size=IL_BATCH, val_every=0)
    clock = _Clock()
    out = root / "il"
    control = RunControl(store, out, device=device, max_minutes=MAX_S["il"] / 60, stop_after_steps=IL_STEPS)
    train_il.run(cfg, control, clock)
    return out / "checkpoint", IL_BATCH / clock.per_step("IL training")


def _ppo(store: Path, init: Path, root: Path, device: str, envs: int) -> float:
    from pipeline import train_ppo
    from pipeline.training.ppo_config import PPOControl, preset_config

    # every iteration trains the policy too (no value-only warm-up), as most of the quickstart's do
    cfg = preset_config("tiny", num_envs=envs, total_steps=PPO_ITERATIONS * envs * ROLLOUT_STEPS,
                        rollout_steps=ROLLOUT_STEPS, val_every=0, checkpoint_every=10**6, value_warmup=0)  # fmt: skip
    clock = _Clock()
    train_ppo.run(cfg, PPOControl(store, root / "ppo", init, device=device, max_minutes=MAX_S["ppo"] / 60), clock)
    return envs * ROLLOUT_STEPS / clock.per_step("PPO")


def _eval(store: Path, checkpoint: Path, device: str) -> float:
    from model.checkpoint import load_model
    from pipeline.episodes.episode_runner import validate
    from sim.choices import Agents, IdmMode, Protocol

    model, layout, _ = load_model(checkpoint, device)
    model.to(device).eval()
    clock = _Clock()
    for run in range(1 + EVAL_REPEATS):  # a warm-up on two scenarios first
        if run > 1 and clock.times[-1] - clock.times[0] > MAX_S["eval"]:
            break
        validate(model, layout, store, "val", 2 if run == 0 else None, Agents.REACTIVE, IdmMode.WAYMAX,
                 Protocol.FULL_EPISODE, device, "il")  # fmt: skip
        clock("", 0, 0)
    return CAL_VAL / clock.per_step("closed-loop episodes")


def _measure(name: str, fn: Callable):
    """Run one measurement; anything but Ctrl-C becomes one line naming it."""
    try:
        return fn()
    except CalibrationError:
        raise
    except InputError as exc:
        raise CalibrationError(f"calibration ({name}) failed: {exc.one_line()}") from None
    except Exception as exc:  # a bug or a broken install: still one line, with its type
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise CalibrationError(f"calibration ({name}) failed: {type(exc).__name__}: {first}") from None


def calibrate(device: str, ppo_envs: int, scratch: Path | None = None) -> Calibration:
    """Measure this machine's rates (about 15 s on the reference 2-core CPU)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ecd-calibrate-", dir=scratch) as tmp:
        root = Path(tmp)
        store, ingest_rate = _measure("ingest", lambda: _ingest(root))
        checkpoint, il_rate = _measure("IL steps", lambda: _il(store, root, device))
        ppo_rate = _measure("PPO iterations", lambda: _ppo(store, checkpoint, root, device, ppo_envs))
        eval_rate = _measure("closed-loop episodes", lambda: _eval(store, checkpoint, device))
    cal = Calibration(device, _sig(ingest_rate), _sig(il_rate), _sig(ppo_rate), _sig(eval_rate), ppo_envs,
                      round(time.perf_counter() - t0, 1))  # fmt: skip
    cal.check()
    return cal
