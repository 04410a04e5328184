"""`opt`: a configuration field that carries its command-line help (no dependencies: every floor's
configurations use it; pipeline/util/config_cli.py makes the options from it)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import MISSING, field
from typing import Any


def opt(default: Any = MISSING, help: str = "", *, factory: Callable[[], Any] | None = None, **cli: Any) -> Any:
    """A dataclass field with its command-line help. `cli` may hold: panel (the help's group), min,
    max, show_default, signed (a tuple of floats may be negative), flag (the option's name where it
    cannot be the field's), cli_type and cli_default (the option's type and default where the
    command line differs from in-process callers, e.g. `--device auto`), convert (turns the option's
    value into the field's), and option=False (a field that is no option)."""
    metadata = {"help": help, **cli}
    if factory is not None:
        return field(default_factory=factory, metadata=metadata)
    return field(default=default, metadata=metadata)
