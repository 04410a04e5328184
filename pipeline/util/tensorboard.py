"""TensorBoard scalars of a training run (RUN/tensorboard/), when tensorboard is installed and
this is the process that logs (rank 0); silently nothing otherwise. A row of a CSV log becomes one
scalar per finite number, under `prefix/column` at the given step.
"""

from __future__ import annotations

import math
from pathlib import Path


class Board:
    """TensorBoard scalars when tensorboard is installed (silently nothing otherwise)."""

    def __init__(self, run: Path, enabled: bool) -> None:
        self.writer = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(run / "tensorboard"))
            except ImportError:
                pass

    def log(self, row: dict, step: int, prefix: str) -> None:
        if self.writer is None:
            return
        for k, v in row.items():
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                self.writer.add_scalar(f"{prefix}/{k}", v, step)
        self.writer.flush()
