"""The stages' named choices as enums, in a module without torch or matplotlib: the CLI builds its
options from them (and from sim/choices.py), so `ecd --help` answers at once."""

from __future__ import annotations

from enum import StrEnum


class Mode(StrEnum):
    SCENES = "scenes"
    GRID = "grid"
    EPISODES = "episodes"


class Format(StrEnum):
    GIF = "gif"  # animation
    PNG = "png"  # 4 frames, 2 x 2


class Method(StrEnum):
    RANDOM = "random"


class Policy(StrEnum):
    IL = "il"  # behaviour cloning (this module); PPO lands next


class LossUnits(StrEnum):
    NORMALIZED = "normalized"  # weights apply to actions / half their range (Waymax's normalize_actions)
    RAW = "raw"


class LrSchedule(StrEnum):
    CONSTANT = "constant"  # the paper
    COSINE = "cosine"  # to 0 over all epochs' steps
