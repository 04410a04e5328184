"""`ecd tokenise`'s configuration (`TokeniseConfig`) and how a token folder's plan.json reads as one.
No torch here: the CLI builds its options from these fields (pipeline/util/config_cli.py)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from model.presets import LAYOUT_HELP, LayoutName
from pipeline.util.defaults import DEFAULT_STORE
from pipeline.util.device import Device, resolve_device
from pipeline.util.input_error import InputError
from pipeline.util.replays import Replays
from sim.choices import Dynamics
from sim.option_field import opt

TOKEN_CHUNK = 32  # scenarios per shard (`ecd tokenise --chunk`)


@dataclass(frozen=True)
class TokeniseConfig:
    store: Path = opt(help="Scenario store.", cli_default=DEFAULT_STORE)
    split: str = opt("train", "Split: train, val or test.")
    dynamics: Dynamics = opt(Dynamics.BICYCLE, "Action space of the expert labels: bicycle or delta.")
    subset: Path | None = opt(None, "Subset manifest (JSON with 'ids', or one id per line).")
    out: Path | None = opt(None, "Output (default STORE/tokens/SPLIT-DYNAMICS[-LAYOUT][-replaysN-HASH]).")
    chunk: int = opt(TOKEN_CHUNK, "Scenarios per shard.", min=1)
    ego_token: bool = opt(True, "delta: include the ego token (SPEC omits it; docs/model.md).")
    device: str = opt("cpu", "auto (cuda when available), cpu or cuda.", cli_type=Device, cli_default=Device.AUTO,
                      convert=resolve_device)  # fmt: skip
    # corrective replays per scenario (pipeline/tokens/shards.py)
    replays: Replays = opt(factory=Replays)
    layout: LayoutName = opt(LayoutName.PAPER, LAYOUT_HELP)  # the token layout by name (model/tokens.py LAYOUTS)

    def __post_init__(self) -> None:
        object.__setattr__(self, "dynamics", Dynamics.parse(self.dynamics))
        if self.dynamics is Dynamics.BICYCLE and not self.ego_token:
            raise InputError("--no-ego-token is for delta only (the bicycle model always has the ego token)")


def plan_record_options(plan: dict, path: Path) -> dict:
    """A token folder's plan.json (or manifest.json) as `ecd tokenise`'s options; not its folder
    (--out names it)."""
    if plan.get("format") != "ecd-tokens" or "chunks" not in plan:
        raise InputError(f"--config {path}: not the plan of a token folder (ecd tokenise's plan.json)")
    layout = plan.get("layout") or {}
    out = {"store": plan["store"], "split": plan["split"], "dynamics": plan["dynamics"],
           "ego_token": layout.get("ego", True), "layout": LayoutName.of_record(layout)}  # fmt: skip
    if plan.get("subset"):
        out["subset"] = plan["subset"]
    if plan.get("chunks"):
        out["chunk"] = len(plan["chunks"][0])
    if plan.get("replays"):
        out["replays"] = {k: v for k, v in plan["replays"].items() if k != "driver_sha256"}
    return out
