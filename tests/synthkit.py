"""The small synthetic data set shared by tests: one scenario per SUMO run, every family in train."""

from __future__ import annotations

from pathlib import Path

from pipeline.synth.generate import SynthConfig
from pipeline.synth.scenarios import WindowConfig

SMALL_WINDOWS = WindowConfig(warmup_s=30.0, windows_per_run=1, sdcs_per_window=1)


def small_synth_config(out: Path, **kw) -> SynthConfig:
    return SynthConfig(out=out, train=5, val=2, seed=3, windows=SMALL_WINDOWS, **kw)
