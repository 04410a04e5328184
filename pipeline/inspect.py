"""`ecd inspect`: counts, sizes, per-scenario statistics and the manifest summary of a store."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.store.info import describe


@dataclass(frozen=True)
class InspectConfig:
    store: Path


def run(cfg: InspectConfig) -> str:
    return describe(cfg.store)
