"""`ecd inspect`: counts, sizes, per-scenario statistics and the manifest summary of a store."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.store.info import describe, describe_scenarios, verify
from pipeline.util.progress import Progress


@dataclass(frozen=True)
class InspectConfig:
    store: Path
    per_scenario: bool = False  # instead: one line per scenario (SDC slot, valid objects, roadgraph by type)
    split: str | None = None  # with per_scenario: only this split
    verify: bool = False  # also read every byte of every shard (page checksums, sizes, row counts)


def run(cfg: InspectConfig, progress: Progress | None = None) -> str:
    text = describe_scenarios(cfg.store, cfg.split) if cfg.per_scenario else describe(cfg.store)
    return text + "\n" + verify(cfg.store, progress) if cfg.verify else text
