"""Refuse or resume an output directory: the one rule every stage that writes a folder follows.

A stage records the fingerprint of what it is writing (its resolved configuration and inputs) in
a marker file inside the folder before anything else. A later run into the same folder:
- with the same fingerprint resumes (finished parts are kept; the stage skips them);
- with another fingerprint is refused, and so is a non-empty folder without the marker;
- for stages that resume only when asked (`--resume`, training), the flag must match too.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.util.errors import InputError


def claim_output_dir(out: Path, marker: str, key: str, what: str, resume: bool | None = None) -> bool:
    """Check `out` for a run whose marker file (JSON with "fingerprint") is `marker`; returns True
    when `out` already holds this same work (resume), False when it is new or empty.

    what: how messages name the contents ("an evaluation", "tokens", "a training run").
    resume: None = resume whenever the fingerprints agree; True/False = the caller's --resume flag.
    """
    out = Path(out)
    path = out / marker
    if path.is_file():
        try:
            old = json.loads(path.read_text()).get("fingerprint")
        except (OSError, ValueError, AttributeError):
            raise InputError(f"{path}: unreadable ({what}); choose another --out") from None
        if resume is False:
            raise InputError(f"{out}: holds {what}; pass --resume to continue it or choose another --out")
        if old != key:
            raise InputError(f"{out}: holds {what} made with different arguments or data; choose another --out")
        return True
    if resume:
        raise InputError(f"{out}: nothing to resume (no {marker})")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out}: exists and does not hold {what} of ecd; choose another --out")
    return False
