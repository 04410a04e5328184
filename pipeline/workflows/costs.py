"""The cost model of `ecd quickstart` and `ecd reproduce`: seconds per stage on the reference
machine (2-core Xeon, torch 2.13.0+cpu), from rates measured end to end.

Sources: `make run` on a fresh clone (2026-12-18, after issue 27, docs/quickstart.md: synth,
ingest, IL tiny with its validations, embed, PPO tiny at 64 envs, reactive and log-replay
evaluation) and docs/benchmarks.md (PPO tiny at 256 envs over 204,800 env-steps; `paper` IL and
PPO, SNE maps of 10 K and 100 K points, embedding rates: measured before issue 27, whose encoder
changes made the transformer faster, so the `paper` rates are conservative). A rate a (preset,
device) was never measured at is None: the estimate is unknown.

Another machine: `Speed`, this machine's speed per kind of work relative to the reference machine,
from the quickstart's calibration (pipeline/workflows/calibrate.py): the rates it measures here
divided by what the same measurement gave on the reference machine (`CALIBRATION_REFERENCE`). A
stage's estimate here is its reference estimate divided by its kind's speed (`ecd quickstart`;
`ecd reproduce` estimates for the reference machine). RATES and CALIBRATION_REFERENCE are measured
on the same machine with the same code: re-measure both together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

SAMPLES_PER_SCENARIO = 80  # IL samples (scenario-steps t = 10..89) per training scenario
# A corrective replay (`ecd tokenise --replays.count`, pipeline/tokens/shards.py) adds about the log's samples again
# (the rows off the logged path by more than max_error dropped: 2.95 x 80 rows per scenario with 2 replays on the
# benchmark store), and its tracker's drive costs this much per scenario while tokenising (200 scenarios with 2
# replays: 17.7 s against 7.7 s without, one thread, 2026-12-24)
REPLAY_TOKENISE_S = 0.025


@dataclass(frozen=True)
class LayoutCost:
    """A token layout's cost against the paper's, per kind of work (1: the same)."""

    ppo: float = 1.0  # PPO end to end (its observation is made every step)
    eval: float = 1.0  # closed-loop episodes of a learned planner


# The path layout (model/tokens.py) samples each step's path at fixed arc lengths: `tiny` PPO at the quickstart's
# 64 envs (1,616 against 1,635 env-steps/s) and its episodes (43.7 against 45.9 /s), measured against the paper's
# layout, alternating, on an idle 2-core machine (docs/benchmarks.md, "The path layout's cost"). path-clock adds two
# numbers per scene to it (model/tokens.py clock_features): costed as path, its difference below what two
# alternating pairs resolve (docs/benchmarks.md, "The path-clock layout's cost").
LAYOUT_COST = {"paper": LayoutCost(), "path": LayoutCost(ppo=1.024, eval=1.05)}
LAYOUT_COST["path-clock"] = LAYOUT_COST["path"]


@dataclass(frozen=True)
class Rates:
    """Per-second rates of one model size on one device."""

    il_samples: float  # IL training samples, closed-loop validations included
    ppo_env_steps: dict[int, float]  # PPO env-steps end to end, by the number of envs they were measured at
    embed_scenarios: float  # `ecd embed` scenarios
    eval_episodes: float  # closed-loop episodes of a learned planner of this size, log replay and reactive alike


RATES = {
    ("tiny", "cpu"): Rates(il_samples=2_440.0, ppo_env_steps={64: 1_020.0, 256: 1_900.0}, embed_scenarios=500.0,
                           eval_episodes=19.9),
    ("paper", "cpu"): Rates(il_samples=40.0, ppo_env_steps={64: 19.0}, embed_scenarios=190.0, eval_episodes=10.0),
}  # fmt: skip
# `ecd synth` (SUMO and the encoder of WOMD records) costs by the simulated seconds of its runs (a network's
# warm-up and its windows, pipeline/synth/generate.py), not by the scenarios they are cut into: make run's 679
# scenarios (3,102 simulated s) took 53 s on 2 workers
SYNTH_WALL_S_PER_RUN_S = 53.1 * 2 / 3101.7  # one worker's seconds per simulated second
INGEST_SCENARIOS_PER_S = 80.0
IL_OVERHEAD_S, PPO_OVERHEAD_S = 10.0, 20.0  # start-up, tokenising a small split, the first validation
# SNE-Sampling: t-SNE and k-means, linear in the pool (10 K points 30 s, 100 K 182 s; 320 points 10 s)
SNE_BASE_S, SNE_PER_POINT_S = 10.0, 0.0017


# What pipeline/workflows/calibrate.py measures on the reference machine, per second: the median of five
# calibrations, each in a fresh process as the quickstart's is (its imports and first calls cold), with
# nothing else running, the same hour and code as RATES' make run (2026-12-18, after issue 27). Re-measure:
# `python -c "from pipeline.workflows.calibrate import calibrate; print(calibrate('cpu', 64).rates())"`,
# several times on an idle machine, together with a make run for RATES.
CALIBRATION_REFERENCE = {
    "ingest_scenarios": 65.8, "il_samples": 3_990.0, "ppo_env_steps": 1_607.0, "eval_episodes": 6.77,
}  # fmt: skip


@dataclass(frozen=True)
class Speed:
    """A machine's speed relative to the reference machine, per kind of work (measured / reference
    rate of the calibration; 2 = twice as fast). All 1: the reference machine."""

    host: float = 1.0  # CPU work outside the model: ecd synth (SUMO), ingest, SNE-Sampling, the report
    il: float = 1.0  # the model's training steps and forward passes: IL (its validations too), embedding
    ppo: float = 1.0  # PPO end to end (rollout and update)
    eval: float = 1.0  # closed-loop episodes of a learned planner: evaluation, rendering

    @classmethod
    def measured(cls, rates: dict[str, float], reference: dict[str, float] | None = None) -> Speed:
        """From a calibration's rates (ingest_scenarios, il_samples, ppo_env_steps, eval_episodes).
        Synth has no measurement of its own (one SUMO network takes tens of seconds): it takes the
        host's, ingest's."""
        ref = reference or CALIBRATION_REFERENCE
        f = {k: float(rates[k]) / float(ref[k]) for k in ref}
        return cls(host=f["ingest_scenarios"], il=f["il_samples"], ppo=f["ppo_env_steps"], eval=f["eval_episodes"])


def _rates(preset: str, device: str) -> Rates | None:
    return RATES.get((str(preset), str(device)))


def il_seconds(
    preset: str, device: str, scenarios: int, epochs: int, processes: int = 1, replays: int = 0
) -> float | None:
    """Training `epochs` passes over `scenarios` scenarios' samples, each scenario with `replays`
    corrective replays (their tokenising included)."""
    r = _rates(preset, device)
    if r is None:
        return None
    samples = scenarios * SAMPLES_PER_SCENARIO * (1 + replays) * epochs
    return IL_OVERHEAD_S + scenarios * replays * REPLAY_TOKENISE_S + samples / (r.il_samples * processes)


def ppo_seconds(preset: str, device: str, env_steps: int, envs: int, processes: int = 1) -> float | None:
    """PPO for `env_steps` env-steps at `envs` envs (the rate measured at the nearest env count)."""
    r = _rates(preset, device)
    if r is None:
        return None
    nearest = min(r.ppo_env_steps, key=lambda n: abs(n - envs))
    return PPO_OVERHEAD_S + env_steps / (r.ppo_env_steps[nearest] * processes)


def eval_seconds(preset: str, device: str, episodes: int) -> float | None:
    r = _rates(preset, device)
    return None if r is None else episodes / r.eval_episodes


def embed_seconds(preset: str, device: str, scenarios: int) -> float | None:
    r = _rates(preset, device)
    return None if r is None else 1.0 + scenarios / r.embed_scenarios


def sample_seconds(method: str, pool: int) -> float:
    """A random subset is instant; SNE-Sampling maps the pool."""
    return 1.0 if str(method) == "random" else SNE_BASE_S + SNE_PER_POINT_S * pool


def synth_seconds(train: int, val: int, workers: int = 2) -> float:
    """`ecd synth` of both splits: the runs a drop-free split needs (at least one per worker), each
    its warm-up and windows long."""
    from pipeline.synth.generate import SynthConfig, duration_s

    cfg = SynthConfig(out=Path("."), train=train, val=val)
    simulated = 0.0
    for count in (train, val):
        w = cfg.split_windows(count)
        simulated += max(math.ceil(count / (w.windows_per_run * w.sdcs_per_window)), workers) * duration_s(w)
    return simulated * SYNTH_WALL_S_PER_RUN_S / workers


def ingest_seconds(scenarios: int) -> float:
    return scenarios / INGEST_SCENARIOS_PER_S


def fmt_duration(seconds: float | None) -> str:
    """Seconds as a person reads them: 40 s, 27 min, 3.1 h, 2.5 days."""
    if seconds is None:
        return "no measured rate"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    if seconds < 2 * 86400:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"
