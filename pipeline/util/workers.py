"""Worker processes that leave Ctrl-C to their parent and die with it.

The terminal sends SIGINT to the whole process group: to `ecd` and to each of its pool workers. A
worker that took it would print its own KeyboardInterrupt traceback and drop the unit it was
writing; instead the workers ignore SIGINT, the parent alone stops (it cancels the queued work,
waits for the units in flight, whose files are written atomically, and prints one line), and the
next run resumes.

    ProcessPoolExecutor(max_workers=n, mp_context=worker_context(), initializer=worker_init)

`worker_context()` is the spawn context whose processes start with SIGINT blocked, so that even a
worker still importing its modules (before `worker_init` runs) never sees the signal;
`worker_init` then ignores SIGINT for good and asks the kernel for SIGTERM when the parent dies.
"""

from __future__ import annotations

import os
import signal
import sys
from multiprocessing.context import SpawnContext, SpawnProcess


def _die_with_parent() -> None:
    """On Linux, the kernel sends SIGTERM to a worker whose parent died (a killed `ecd ingest` leaves
    no workers behind writing into the store)."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
        if os.getppid() == 1:  # the parent died before the call
            os._exit(1)


def worker_init() -> None:
    """Pool initialiser: ignore SIGINT (the parent handles Ctrl-C) and die with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # also drops a SIGINT pending since the start
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    _die_with_parent()


class _QuietSpawnProcess(SpawnProcess):
    """A spawned process whose interpreter starts with SIGINT blocked (the mask survives exec)."""

    def start(self) -> None:
        if not hasattr(signal, "pthread_sigmask"):
            return super().start()
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            super().start()
        finally:  # a Ctrl-C that came meanwhile reaches the parent now
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _QuietSpawnContext(SpawnContext):
    Process = _QuietSpawnProcess


_CONTEXT = _QuietSpawnContext()


def worker_context() -> SpawnContext:
    """The multiprocessing context of ecd's worker pools (spawn, SIGINT blocked from the start)."""
    return _CONTEXT
