"""Refuse or resume an output directory: the one rule every stage that writes a folder follows.

A stage records the fingerprint of what it is writing (its resolved configuration and inputs) in
a marker file inside the folder before anything else. A later run into the same folder:
- with the same fingerprint resumes (finished parts are kept; the stage skips them);
- with another fingerprint is refused, and so is a non-empty folder without the marker;
- for stages that resume only when asked (`--resume`, training), the flag must match too;
- a folder whose marker is there but whose completion marker is not (a killed run) is named
  incomplete, with the command that finishes it.

The writing process holds the folder's writer lock (OUT/.ecd-writer.lock, pipeline/util/lock.py)
from the claim until its command ends: a second writer is refused at once, naming the holder; a lock left
by a killed process is taken over (the resume path).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from pipeline.util import lock
from pipeline.util.input_error import InputError

LOCK_NAME = ".ecd-writer.lock"  # inside the output folder; not part of its contents


def claim_output_dir(
    out: Path,
    marker: str,
    key: str,
    what: str,
    resume: bool | None = None,
    complete: str | None = None,
    finish: Callable[[dict], str] | None = None,
    take_lock: bool = True,
) -> bool:
    """Check `out` for a run whose marker file (JSON with "fingerprint") is `marker`; returns True
    when `out` already holds this same work (resume), False when it is new or empty.

    what: how messages name the contents ("an evaluation", "tokens", "a training run").
    resume: None = resume whenever the fingerprints agree; True/False = the caller's --resume flag.
    complete: the file a finished run writes last; with `finish(old marker record) -> command`, a
    folder with another fingerprint and no `complete` is refused as incomplete, naming the command
    that finishes it.
    take_lock: hold the folder's writer lock (False: another process of this run holds it, as the
    other ranks of a torchrun training).
    """
    out = Path(out)
    if take_lock:
        lock.acquire(out / LOCK_NAME, f"{out} ({what})", "wait for it to finish, or choose another --out")
    path = out / marker
    if path.is_file():
        try:
            record = json.loads(path.read_text())
            old = record.get("fingerprint")
        except (OSError, ValueError, AttributeError):
            raise InputError(f"{path}: unreadable ({what}); choose another --out") from None
        if resume is False:
            raise InputError(f"{out}: holds {what}; pass --resume to continue it or choose another --out")
        if old != key:
            if complete is not None and finish is not None and not (out / complete).is_file():
                raise InputError(f"{out}: holds {what} that is incomplete (stopped before {complete} was written) and "
                                 f"was made with other arguments or data; finish it with `{finish(record)}` (it "
                                 "resumes), or choose another --out")  # fmt: skip
            raise InputError(f"{out}: holds {what} made with different arguments or data; choose another --out")
        return True
    if resume:
        raise InputError(f"{out}: nothing to resume (no {marker})")
    if out.exists() and (not out.is_dir() or any(p.name != LOCK_NAME for p in out.iterdir())):
        raise InputError(f"{out}: exists and does not hold {what} of ecd; choose another --out")
    return False


def release_output_dir(out: Path) -> None:
    """Let go of the writer lock of `out` (before a stage removes a folder it made and left empty)."""
    lock.release(Path(out) / LOCK_NAME)
