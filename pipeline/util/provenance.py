"""Code version and config fingerprints recorded in every output directory."""

from __future__ import annotations

import hashlib
import json
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path

_REPO = Path(__file__).resolve().parents[2]


@lru_cache(maxsize=1)
def code_version() -> dict:
    """{'package': ecd version, 'git_commit': sha or None, 'git_dirty': bool or None}."""
    try:
        package = metadata.version("ecd")
    except metadata.PackageNotFoundError:
        package = "unknown"
    commit = dirty = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=_REPO, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=_REPO, capture_output=True, text=True,
            timeout=10, check=True,
        ).stdout  # fmt: skip
        dirty = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {"package": package, "git_commit": commit, "git_dirty": dirty}


def fingerprint(obj: object) -> str:
    """sha256 of the canonical JSON of obj (first 16 hex digits)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
