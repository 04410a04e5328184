"""Option parsing shared by the stages: comma lists, with the user error on bad input."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable

from pipeline.util.input_error import InputError


def split_list(text: str) -> list[str]:
    """'a, b,,c' -> ['a', 'b', 'c']."""
    return [v for v in (p.strip() for p in re.split(r"[,\s]+", text.strip())) if v]


def int_list(text: str, name: str) -> list[int]:
    """Comma-separated positive integers."""
    try:
        values = [int(v) for v in split_list(text)]
    except ValueError:
        raise InputError(f"{name}: expected comma-separated positive integers, got {text!r}") from None
    if not values or min(values) <= 0:
        raise InputError(f"{name}: expected comma-separated positive integers, got {text!r}")
    return values


def float_list(text: str, name: str, signed: bool = False, count: int | None = None) -> list[float]:
    """Comma-separated finite numbers (non-negative unless signed; exactly `count` of them when given)."""
    try:
        values = [float(v) for v in split_list(text)]
    except ValueError:
        raise InputError(f"{name}: expected comma-separated numbers, got {text!r}") from None
    if not values or any((v < 0 and not signed) or not math.isfinite(v) for v in values):
        kind = "finite" if signed else "non-negative"
        raise InputError(f"{name}: expected comma-separated {kind} numbers, got {text!r}")
    if count is not None and len(values) != count:
        raise InputError(f"{name}: expected {count} numbers, got {len(values)} ({text!r})")
    return values


def choice_list(text: str, name: str, choices: Iterable[str]) -> list[str]:
    """Comma-separated names, each one of `choices`."""
    allowed = list(choices)
    values = split_list(text)
    bad = [v for v in values if v not in allowed]
    if bad or not values:
        raise InputError(f"{name}: unknown value {bad[0] if bad else text!r}; expected some of {', '.join(allowed)}")
    return values
