"""IL's configuration (`ecd train il`): what is trained and how (`ILConfig`, fingerprinted), and
where and for how long (`RunControl`, not). Every default lives here; no torch is imported, so the
CLI shows these defaults without loading the trainer."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from model.presets import LAYOUT_HELP, PRESETS, LayoutName, Preset
from pipeline.util.config_cli import RUN_CONTROL, VALIDATION
from pipeline.util.defaults import DEFAULT_STORE
from pipeline.util.device import Device, resolve_device
from pipeline.util.input_error import InputError
from pipeline.util.replays import Replays
from pipeline.util.stage_choices import DataMode, LossUnits, LrSchedule
from sim.choices import Agents, Dynamics, IdmMode, Protocol
from sim.option_field import opt

DEFAULT_WEIGHTS = {Dynamics.BICYCLE: (1.0, 5.0), Dynamics.DELTA: (1.0, 50.0, 50.0)}


_IL_WEIGHTS = "; ".join(f"{d} {','.join(f'{w:g}' for w in ws)}" for d, ws in DEFAULT_WEIGHTS.items())


@dataclass(frozen=True)
class RunControl:
    """Where the data and run live and how long this invocation may go: not part of the training
    configuration's fingerprint (a resumed run may change them)."""

    store: Path = opt(help="Scenario store.", cli_default=DEFAULT_STORE)
    out: Path = opt(help="Run directory.", cli_default=Path("runs/il"))
    split: str = opt("train", "Split: train, val or test.")
    subset: Path | None = opt(None, "Subset manifest (JSON with 'ids', or one id per line).")
    # default STORE/tokens/SPLIT-DYNAMICS[-LAYOUT][-replaysN-HASH] (made if missing)
    tokens: Path | None = opt(None, "Tokenised shards (default: made in STORE/tokens).")
    resume: bool = opt(False, "Continue the run in --out (same configuration).", panel=RUN_CONTROL)
    device: str = opt("cpu", "auto (cuda when available), cpu or cuda.", cli_type=Device, cli_default=Device.AUTO,
                      convert=resolve_device)  # fmt: skip
    max_minutes: float | None = opt(None, "Stop (and save) after this many minutes of training.", panel=RUN_CONTROL)
    stop_after_steps: int | None = opt(None, "Stop (and save) after N optimiser steps in this invocation.", min=1,
                                       panel=RUN_CONTROL)  # fmt: skip
    # the layout of the tokens made when missing (model/tokens.py LAYOUTS)
    layout: LayoutName = opt(LayoutName.PAPER, LAYOUT_HELP)
    # their corrective replays (pipeline/tokens/shards.py; ecd tokenise --replays.*)
    replays: Replays = opt(factory=Replays)


@dataclass(frozen=True)
class ILConfig:
    dynamics: Dynamics = opt(Dynamics.BICYCLE, "Action space: bicycle or delta (the paper's waypoints).")
    preset: Preset = opt(Preset.PAPER, "Model size.")
    lr: float = opt(1e-4, "Adam learning rate.")
    lr_schedule: LrSchedule = opt(LrSchedule.CONSTANT, "constant (paper) or cosine.")
    warmup_steps: int = opt(0, "Linear learning-rate warm-up from 0 over this many optimiser steps.", min=0)
    epochs: int = opt(5, "Passes over the samples.", min=1)
    batch_size: int = opt(3000, "Samples per optimiser step per process (paper: 6 x 500).", min=1)
    weights: tuple[float, ...] = opt((), f"L1 weights per action dimension (default: {_IL_WEIGHTS}).",
                                     show_default=False)  # fmt: skip
    loss_units: LossUnits = opt(LossUnits.NORMALIZED, "Weights on normalized or raw actions.")
    seed: int = opt(0, "Seed of initialisation and sample order.")
    val_every: int = opt(1, "Closed-loop validation every n epochs (0: never).", min=0, panel=VALIDATION)
    val_split: str = opt("val", "Validation split.", panel=VALIDATION)
    val_limit: int | None = opt(None, "Only the first N scenarios.", min=1, panel=VALIDATION)
    val_agents: Agents = opt(Agents.LOG, "log or reactive.", panel=VALIDATION)
    val_idm: IdmMode = opt(IdmMode.WAYMAX, "Reactive agents' conventions.", panel=VALIDATION)
    # validation metrics (sim/protocol.py); RUN/best maximises its AR
    val_protocol: Protocol = opt(Protocol.FULL_EPISODE, "full-episode or end-at-arrival.", panel=VALIDATION)
    # tokens with the ego token (always for bicycle; model/tokens.py)
    ego_token: bool = opt(True, "delta: tokens with the ego token (SPEC omits it).")
    dropout: float | None = opt(None, "Override the preset's dropout.")
    extra: dict = opt(factory=dict, option=False)
    data: DataMode = opt(DataMode.MEMORY, "memory: every sample in RAM; stream: shards read lazily, memory bounded "
                         "by --shuffle-buffer (pipeline/tokens/stream.py, docs/model.md).")  # fmt: skip
    shuffle_buffer: int = opt(0, "stream: samples in the shuffle buffer (0: 10 batches).", min=0)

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


IL_RECORD_INPUTS = ("store", "tokens")


def run_record_options(record: dict, path: Path) -> dict:
    """An IL run's config.json as `ecd train il`'s options: its configuration, its store and the
    tokens it trained on (with their layout); not its run folder (--out names the new one)."""
    if record.get("policy") != "il":
        kind = f"ecd train {record['policy']}" if "policy" in record else "another stage"
        raise InputError(f"--config {path}: a record of {kind}, not of ecd train il")
    config = {k: v for k, v in record["config"].items() if k not in ("raw_weights", "extra")}
    if record["config"].get("extra"):
        raise InputError(f"--config {path}: the run has extra settings ({record['config']['extra']}) no option sets")
    return {**config, **{k: record[k] for k in IL_RECORD_INPUTS if k in record},
            "layout": LayoutName.of_record(record.get("layout", {}))}  # fmt: skip
