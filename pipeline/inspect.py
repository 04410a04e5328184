"""`ecd inspect`: counts, sizes, per-scenario statistics and the manifest summary of a store."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.store.info import describe, describe_scenarios


@dataclass(frozen=True)
class InspectConfig:
    store: Path
    per_scenario: bool = False  # instead: one line per scenario (SDC slot, valid objects, roadgraph by type)
    split: str | None = None  # with per_scenario: only this split


def run(cfg: InspectConfig) -> str:
    return describe_scenarios(cfg.store, cfg.split) if cfg.per_scenario else describe(cfg.store)
