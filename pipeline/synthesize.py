"""`ecd synth`: WOMD-format TFRecords from SUMO traffic on generated networks (pipeline/synth/).

The embedded default data that `ecd ingest` uses when it is given no source: pipeline/synth/default_data.py.
"""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.synth.run import SynthConfig, summary_table, synth
from pipeline.util.progress import Progress


@dataclass(frozen=True)
class SynthStageConfig:
    synth: SynthConfig
    workers: int = 2  # worker processes (the output is identical for any count)


def run(cfg: SynthStageConfig, progress: Progress | None = None) -> str:
    """Generate the data; returns the summary table."""
    return summary_table(synth(cfg.synth, workers=cfg.workers, progress=progress))
