"""The progress callback every stage accepts: `progress(label, done, total)`.

Stages call it as work finishes (label names the task: a split, a run, a planner); the CLI turns
it into progress bars. None means silent.
"""

from __future__ import annotations

from collections.abc import Callable

Progress = Callable[[str, int, int], None]


def report(progress: Progress | None, label: str, done: int, total: int) -> None:
    if progress is not None:
        progress(label, done, total)
