"""`ecd` command lines from stage configurations, and where the `ecd` executable is.

`ecd reproduce` builds each step as the configuration objects its stage runs on (the ones the
quickstart hands to the stages in process) and turns them into the command line that makes the
CLI build the same objects: every field that differs from the CLI's own default, plus the fields
named in `always`, as `--field-name value` (a bool as --x/--no-x, a tuple as a comma list).
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import fields, is_dataclass
from enum import Enum
from pathlib import Path

# Fields whose option is not --field-name (EvalConfig), and fields that are no option of their command.
OPTION_NAMES = {"planners": "--planner", "max_yaw_deg": "--max-yaw"}
NOT_OPTIONS = {"shard", "extra", "runs"}


def ecd_executable() -> str:
    """The `ecd` on PATH, else the one beside this Python (a venv's bin/ not on PATH)."""
    return shutil.which("ecd") or str(Path(sys.executable).with_name("ecd"))


def _text(value: object) -> str:
    if isinstance(value, Enum):
        return str(value.value)
    if isinstance(value, float):
        return repr(value)
    return str(value)


def option(name: str, value: object) -> list[str]:
    """One field as command-line words."""
    flag = OPTION_NAMES.get(name, "--" + name.replace("_", "-"))
    if isinstance(value, bool):
        return [flag if value else "--no-" + flag[2:]]
    if value is None or is_dataclass(value):
        raise ValueError(f"{flag}: {value!r} has no command-line form")
    if isinstance(value, tuple | list):
        return [flag, ",".join(_text(v) for v in value)]
    return [flag, _text(value)]


def options(cfg: object, base: object, always: tuple[str, ...] = ()) -> list[str]:
    """The options that make the CLI build `cfg` where its defaults build `base` (the same type)."""
    words = []
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if f.name in NOT_OPTIONS:
            if value != getattr(base, f.name):
                raise ValueError(f"{type(cfg).__name__}.{f.name} differs from the default and has no option")
            continue
        if f.name in always or value != getattr(base, f.name):
            words += option(f.name, value)
    return words
