"""Shared fixtures: the real WOMD sample (skipped where ../shared is absent) and small stores."""

from __future__ import annotations

from pathlib import Path

import pytest
from procedural import write_scenarios

REPO = Path(__file__).resolve().parents[1]
WOMD_SAMPLE = REPO.parent / "shared" / "data" / "womd" / "motion_data_one_example.tfrecord"


# Tests that need SUMO (the synthetic data sets) are slow by rule: `make test-fast` leaves them out.
SUMO_FIXTURES = {"synth_dir", "synth_store", "default_store", "nets"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if SUMO_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def womd_sample() -> Path:
    if not WOMD_SAMPLE.is_file():
        pytest.skip(f"real WOMD sample not found at {WOMD_SAMPLE} (it lives in ../shared, outside a user's clone)")
    return WOMD_SAMPLE


@pytest.fixture(scope="session")
def womd_scenario_sample() -> Path:
    """The real Scenario-proto sample (scenario 637f20cafde22ff8)."""
    path = WOMD_SAMPLE.parent / "motion_data_one_scenario.tfrecord"
    if not path.is_file():
        pytest.skip(f"real WOMD Scenario sample not found at {path} (it lives in ../shared)")
    return path


@pytest.fixture(scope="session")
def procedural_file(tmp_path_factory) -> Path:
    """Twelve procedural scenarios in one uncompressed TFRecord."""
    return write_scenarios(tmp_path_factory.mktemp("proc") / "proc.tfrecord", 12, seed=7, prefix="proc")


@pytest.fixture(scope="session")
def procedural_store(tmp_path_factory) -> Path:
    """A store of procedural scenarios (no SUMO): 12 train (the procedural_file's) and 6 val."""
    from pipeline.store.ingest_jobs import IngestConfig, run

    root = tmp_path_factory.mktemp("pstore")
    train = write_scenarios(root / "train.tfrecord", 12, seed=7, prefix="proc")
    val = write_scenarios(root / "val.tfrecord", 6, seed=8, prefix="pval")
    store = root / "store"
    for split, path in (("train", train), ("val", val)):
        run(IngestConfig(sources=(str(path),), out=store, split=split))
    return store


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    """The small synthetic data set (tests/synthkit.py): 5 train + 2 val scenarios, every family."""
    from synthkit import small_synth_config

    from pipeline.synth.generate import synth

    out = tmp_path_factory.mktemp("synth")
    synth(small_synth_config(out), workers=2)
    return out


@pytest.fixture(scope="session")
def synth_store(synth_dir, tmp_path_factory) -> Path:
    """synth_dir ingested into a store (splits train and val)."""
    from typer.testing import CliRunner

    from cli import app

    store = tmp_path_factory.mktemp("store") / "store"
    for split in ("train", "val"):
        res = CliRunner().invoke(
            app, ["ingest", str(synth_dir / f"{split}.tfrecord"), "--out", str(store), "--split", split]
        )
        assert res.exit_code == 0, res.output
    return store


@pytest.fixture(scope="session")
def womd_store(womd_sample, tmp_path_factory) -> Path:
    """The real WOMD sample ingested as split val."""
    from typer.testing import CliRunner

    from cli import app

    store = tmp_path_factory.mktemp("wstore") / "store"
    res = CliRunner().invoke(app, ["ingest", str(womd_sample), "--out", str(store), "--split", "val"])
    assert res.exit_code == 0, res.output
    return store


@pytest.fixture(scope="module")
def il_checkpoint(tmp_path_factory):
    """An untrained tiny bicycle model saved as an IL checkpoint (PPO and embedding only need its shape)."""
    import torch

    from model.checkpoint import save_checkpoint
    from model.network import EasyChauffeur
    from model.tokens import TokenLayout

    torch.manual_seed(3)
    path = tmp_path_factory.mktemp("il") / "checkpoint"
    save_checkpoint(path, EasyChauffeur("tiny", "bicycle"), TokenLayout.for_dynamics("bicycle"), {"policy": "il"})
    return path
