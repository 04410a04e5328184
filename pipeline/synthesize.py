"""`ecd synth`: WOMD-format TFRecords from SUMO traffic on generated networks (pipeline/synth/).

Also makes the embedded default data that `ecd ingest` uses when it is given no source.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.synth.run import SynthConfig, summary_table, synth, synth_is_current
from pipeline.util.defaults import DEFAULT_COUNTS, DEFAULT_SEED
from pipeline.util.progress import Progress


@dataclass(frozen=True)
class SynthStageConfig:
    synth: SynthConfig
    workers: int = 2  # worker processes (the output is identical for any count)


def run(cfg: SynthStageConfig, progress: Progress | None = None) -> str:
    """Generate the data; returns the summary table."""
    return summary_table(synth(cfg.synth, workers=cfg.workers, progress=progress))


def ensure_default_data(data_dir: Path, progress: Progress | None = None, workers: int = 2) -> list[tuple[str, Path]]:
    """The embedded default TFRecords as (split, path) pairs; made by `ecd synth` on first use (or
    when stale), printing its summary table."""
    cfg = SynthConfig(out=data_dir, train=DEFAULT_COUNTS["train"], val=DEFAULT_COUNTS["val"], seed=DEFAULT_SEED)
    if not synth_is_current(cfg):
        print(f"generating the embedded default data in {data_dir} (ecd synth, once)", flush=True)
        print(run(SynthStageConfig(cfg, workers), progress), flush=True)
    return [(split, data_dir / f"{split}.tfrecord") for split in DEFAULT_COUNTS]
