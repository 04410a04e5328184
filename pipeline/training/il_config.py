"""IL's configuration (`ecd train il`): what is trained and how (`ILConfig`, fingerprinted), and
where and for how long (`RunControl`, not). Every default lives here; no torch is imported, so the
CLI shows these defaults without loading the trainer."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from model.presets import PRESETS, LayoutName, Preset
from pipeline.util.input_error import InputError
from pipeline.util.replays import Replays
from pipeline.util.stage_choices import DataMode, LossUnits, LrSchedule
from sim.choices import Agents, Dynamics, IdmMode, Protocol

DEFAULT_WEIGHTS = {Dynamics.BICYCLE: (1.0, 5.0), Dynamics.DELTA: (1.0, 50.0, 50.0)}


@dataclass(frozen=True)
class RunControl:
    """Where the data and run live and how long this invocation may go: not part of the training
    configuration's fingerprint (a resumed run may change them)."""

    store: Path
    out: Path
    split: str = "train"
    subset: Path | None = None
    tokens: Path | None = None  # default STORE/tokens/SPLIT-DYNAMICS[-LAYOUT][-replaysN-HASH] (made if missing)
    resume: bool = False
    device: str = "cpu"
    max_minutes: float | None = None  # stop (and save) after this much training time
    stop_after_steps: int | None = None  # stop (and save) after this many optimiser steps in this invocation
    layout: LayoutName = LayoutName.PAPER  # the layout of the tokens made when missing (model/tokens.py LAYOUTS)
    replays: Replays = field(default_factory=Replays)  # their corrective replays (pipeline/tokens/shards.py)


@dataclass(frozen=True)
class ILConfig:
    dynamics: Dynamics = Dynamics.BICYCLE
    preset: Preset = Preset.PAPER
    lr: float = 1e-4
    lr_schedule: LrSchedule = LrSchedule.CONSTANT
    warmup_steps: int = 0  # linear warm-up from 0 to lr over this many optimiser steps
    epochs: int = 5
    batch_size: int = 3000  # samples per optimiser step per process
    weights: tuple[float, ...] = ()  # empty: the paper's for the action space
    loss_units: LossUnits = LossUnits.NORMALIZED
    seed: int = 0
    val_every: int = 1  # closed-loop validation every n epochs (0: never)
    val_split: str = "val"
    val_limit: int | None = None
    val_agents: Agents = Agents.LOG
    val_idm: IdmMode = IdmMode.WAYMAX  # reactive validation agents' conventions
    val_protocol: Protocol = Protocol.FULL_EPISODE  # validation metrics (sim/protocol.py); RUN/best maximises its AR
    ego_token: bool = True  # tokens with the ego token (always for bicycle; model/tokens.py)
    dropout: float | None = None  # override the preset's dropout (None: the preset's)
    extra: dict = field(default_factory=dict)
    data: DataMode = DataMode.MEMORY  # memory: all samples in RAM; stream: read lazily (pipeline/tokens/stream.py)
    shuffle_buffer: int = 0  # stream: samples in the shuffle buffer (0: 10 batches)

    def __post_init__(self) -> None:
        object.__setattr__(self, "dynamics", Dynamics.parse(self.dynamics))
        object.__setattr__(self, "val_agents", Agents.parse(self.val_agents))
        object.__setattr__(self, "val_protocol", Protocol.parse(self.val_protocol))
        if self.dynamics is Dynamics.BICYCLE and not self.ego_token:
            raise InputError("--no-ego-token is for delta only (the bicycle model always has the ego token)")
        if self.preset not in PRESETS:
            raise InputError(f"unknown preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
        object.__setattr__(self, "preset", Preset(self.preset))
        if self.weights and len(self.weights) != self.dynamics.action_dim:
            raise InputError(f"--weights needs {self.dynamics.action_dim} numbers for {self.dynamics}")
        if self.lr <= 0 or self.epochs < 1 or self.batch_size < 1:
            raise InputError("--lr must be > 0, --epochs and --batch-size >= 1")
        for name, kind in (("loss_units", LossUnits), ("lr_schedule", LrSchedule)):
            try:
                object.__setattr__(self, name, kind(getattr(self, name)))
            except ValueError:
                flag, choices = name.replace("_", "-"), ", ".join(k.value for k in kind)
                raise InputError(f"unknown --{flag} {getattr(self, name)!r}; expected {choices}") from None
        if self.warmup_steps < 0:
            raise InputError("--warmup-steps must be >= 0")
        try:
            object.__setattr__(self, "data", DataMode(self.data))
        except ValueError:
            raise InputError(f"unknown --data {self.data!r}; expected memory or stream") from None
        if self.shuffle_buffer < 0 or (self.shuffle_buffer and self.shuffle_buffer < self.batch_size):
            raise InputError(
                f"--shuffle-buffer must hold at least one batch ({self.batch_size}), got {self.shuffle_buffer}"
            )

    @property
    def buffer_samples(self) -> int:
        return self.shuffle_buffer or 10 * self.batch_size

    @property
    def loss_weights(self) -> tuple[float, ...]:
        return self.weights or DEFAULT_WEIGHTS[self.dynamics]

    @property
    def raw_loss_weights(self) -> tuple[float, ...]:
        """The weights per raw action unit: w_d / (half the range of dimension d) if normalised."""
        if self.loss_units == "raw":
            return tuple(self.loss_weights)
        half = [(h - lo) / 2 for lo, h in zip(self.dynamics.action_low, self.dynamics.action_high, strict=True)]
        return tuple(w / r for w, r in zip(self.loss_weights, half, strict=True))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["weights"] = list(self.loss_weights)
        d["raw_weights"] = list(self.raw_loss_weights)
        if self.data is DataMode.MEMORY:  # absent for in-memory runs: runs made before streaming still resume
            del d["data"], d["shuffle_buffer"]
        else:
            d["data"], d["shuffle_buffer"] = str(self.data), self.buffer_samples
        return d
