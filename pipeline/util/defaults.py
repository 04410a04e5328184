"""Where the embedded default data and store live, and how big the default data is."""

from __future__ import annotations

from pathlib import Path

DEFAULT_DATA = Path("data/default")  # `ecd synth` output used when `ecd ingest` gets no source
DEFAULT_STORE = Path("data/store")
DEFAULT_COUNTS = {"train": 160, "val": 80}  # scenarios per split: one network run per family fills a split
DEFAULT_SEED = 0
SYNTH_MAX_RUNS = 400  # `ecd synth`: simulation runs per split at most
DEFAULT_SWEEP_XY = (0.0, 1.0, 2.0, 3.0, 4.0, 5.0)  # m: the paper's Ego-Shifting grid
DEFAULT_SWEEP_YAW = (0.0, 4.0, 8.0, 15.0, 20.0)  # degrees
