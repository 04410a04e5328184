"""Where the `ecd` executable is (the workflows run stages as `ecd` subprocesses)."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path


def ecd_executable() -> str:
    """The `ecd` on PATH, else the one beside this Python (a venv's bin/ not on PATH)."""
    return shutil.which("ecd") or str(Path(sys.executable).with_name("ecd"))
