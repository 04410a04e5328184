"""Evaluation protocols: which episode columns each reported metric averages (SPEC §2, issue 16).

Two protocols (`sim.choices.Protocol`):

- `full-episode` (the default; the published numbers): episodes run all 80 steps (t = 11..90).
  Per episode, AR@τ = (full-episode progress > τ at some step) and no offroad and no overlap in the
  whole episode, for τ in ARRIVAL_THRESHOLDS; AR[95:75] is the mean of the five AR@τ (per episode a
  value in {0, 0.2, ..., 1}, so its mean over episodes is the mean of the five rates); AR90 is
  AR@0.9; OR / CR: offroad / overlap at any step; PR: the full-episode progress at the last step
  (sim/route_progress.py `log_progress`).
- `end-at-arrival` (the paper's text): an episode ends at arrival (route progress > 0.9 with no
  collision or offroad so far); AR is that flag, OR / CR count the steps before the end, PR is
  the route progress at the end.

Each metric is a "rate" (the mean of a 0/1 column: Wilson interval), a "score" (the mean of a
[0, 1] column that averages rates: the conservative Wilson interval at its mean) or a "mean"
(normal interval), pipeline/util/stats.py.
The first metric of a protocol is the one model selection maximises (IL/PPO RUN/best).

A new metric joins by one module: `register_metric(EpisodeMetric(...))` declares its per-step value
(a function of the step's facts, sim/reward_terms.py StepFacts) and how an episode folds the steps
(any, sum, max, mean). From that one declaration the simulator keeps its accumulator (SimState
metric_acc), the episodes get its column (sim/closed_loop.py episode_flags, episodes.parquet) and
every protocol it names lists it after the built-in metrics (summaries, reports, training logs).
tests/test_episode_metrics.py adds one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

from sim.choices import Protocol
from sim.registry import Registry

ARRIVAL_THRESHOLDS = (0.75, 0.80, 0.85, 0.90, 0.95)


def threshold_column(tau: float) -> str:
    """Episode column of AR@τ: ar75, ar80, ..., ar95."""
    return f"ar{round(tau * 100):d}"


@dataclass(frozen=True)
class Metric:
    name: str  # as tables show it
    column: str  # the per-episode column it averages
    kind: str  # "rate" (0/1 column), "score" ([0, 1] mean of rates) or "mean"


_OR = Metric("OR", "offroad", "rate")
_CR = Metric("CR", "collision", "rate")
_METRICS = {
    Protocol.FULL_EPISODE: (
        Metric("AR[95:75]", "ar_mean", "score"),
        Metric("AR90", threshold_column(0.90), "rate"),
        _OR,
        _CR,
        Metric("PR", "log_progress", "mean"),
    ),
    Protocol.END_AT_ARRIVAL: (Metric("AR", "arrived", "rate"), _OR, _CR, Metric("PR", "progress", "mean")),
}


class Fold(StrEnum):
    """How an episode folds a registered metric's per-step values into its column."""

    ANY = "any"  # true at some step (a rate)
    SUM = "sum"
    MAX = "max"
    MEAN = "mean"  # the sum over the steps taken / their number


@dataclass(frozen=True)
class EpisodeMetric:
    metric: Metric  # its name in tables, its episode column, its kind
    value: Callable  # (StepFacts) -> (B,) this step's value (bool or float), on the SDC after the step
    fold: Fold
    protocols: tuple[Protocol, ...] = (Protocol.FULL_EPISODE, Protocol.END_AT_ARRIVAL)  # whose tables list it


EPISODE_METRICS = Registry("episode column")  # by episode column, in registration order


def register_metric(m: EpisodeMetric) -> EpisodeMetric:
    """Add a metric (a column registered twice, or a built-in column, is refused)."""
    if m.metric.column in {x.column for ms in _METRICS.values() for x in ms}:
        raise ValueError(f"episode column {m.metric.column!r} is registered twice")
    return EPISODE_METRICS.add(m.metric.column, m)


def unregister_metric(column: str) -> None:
    EPISODE_METRICS.pop(column, None)


def metrics(protocol: Protocol | str) -> tuple[Metric, ...]:
    """The reported metrics of a protocol, in the paper's column order (AR first, PR last), then the
    registered ones that name it."""
    protocol = Protocol.parse(protocol)
    return _METRICS[protocol] + tuple(m.metric for m in EPISODE_METRICS.values() if protocol in m.protocols)


def primary(protocol: Protocol | str) -> Metric:
    """The metric model selection maximises: AR[95:75] or AR."""
    return metrics(protocol)[0]
