"""Shared fixtures: the real WOMD sample (skipped where ../shared is absent) and small stores."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.procedural import write_scenarios

REPO = Path(__file__).resolve().parents[1]
WOMD_SAMPLE = REPO.parent / "shared" / "data" / "womd" / "motion_data_one_example.tfrecord"


@pytest.fixture(scope="session")
def womd_sample() -> Path:
    if not WOMD_SAMPLE.is_file():
        pytest.skip(f"real WOMD sample not found at {WOMD_SAMPLE} (it lives in ../shared, outside a user's clone)")
    return WOMD_SAMPLE


@pytest.fixture(scope="session")
def procedural_file(tmp_path_factory) -> Path:
    """Twelve procedural scenarios in one uncompressed TFRecord."""
    return write_scenarios(tmp_path_factory.mktemp("proc") / "proc.tfrecord", 12, seed=7, prefix="proc")
