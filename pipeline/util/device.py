"""`--device auto|cpu|cuda`, one rule for every stage; and the process's place among torchrun's."""

from __future__ import annotations

import os
from enum import StrEnum

from pipeline.util.input_error import InputError


class Device(StrEnum):
    AUTO = "auto"
    CPU = "cpu"
    CUDA = "cuda"


def resolve_device(name: Device | str) -> str:
    """auto -> cuda when available, else cpu; an unknown name or missing CUDA is a user error."""
    import torch

    try:
        device = Device(name)
    except ValueError:
        raise InputError(f"unknown device {name!r}; expected auto, cpu or cuda") from None
    if device is Device.AUTO:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device is Device.CUDA and not torch.cuda.is_available():
        raise InputError("--device cuda requested but CUDA is not available")
    return device.value


def torchrun_rank() -> tuple[int, int] | None:
    """(RANK, WORLD_SIZE) when torchrun started this process as one of several, else None."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return (int(os.environ["RANK"]), world) if world > 1 else None
