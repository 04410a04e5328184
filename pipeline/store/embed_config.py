"""`ecd embed`'s configuration (`EmbedConfig`) and how an embedding folder's plan.json reads as one.
No torch here: the CLI builds its options from these fields (pipeline/util/config_cli.py)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.store.sharding import WHOLE, Shard
from pipeline.util.defaults import DEFAULT_STORE
from pipeline.util.device import Device, resolve_device
from pipeline.util.input_error import InputError
from sim.option_field import opt


@dataclass(frozen=True)
class EmbedConfig:
    store: Path = opt(help="Scenario store.", cli_default=DEFAULT_STORE)
    checkpoint: Path = opt(help="IL (or PPO) checkpoint whose encoder embeds.")
    out: Path = opt(help="Output directory (resumes with the same options).", cli_default=Path("runs/embeddings"))
    split: str = opt("train", "Split: train, val or test.")
    subset: Path | None = opt(None, "Only the scenarios of a subset manifest.")
    chunk: int = opt(512, "Scenarios per shard (the streaming unit).", min=1)
    batch: int = opt(128, "Scenarios per encoder pass.", min=1)
    device: str = opt("cpu", "auto (cuda when available), cpu or cuda.", cli_type=Device, cli_default=Device.AUTO,
                      convert=resolve_device)  # fmt: skip
    shard: Shard = opt(WHOLE, option=False)  # this process's part of the chunks (pipeline/store/sharding.py)

    @property
    def out_dir(self) -> Path:
        """Where this process writes: out, or out/shard-IIIII-of-NNNNN/ for one shard of several."""
        return self.shard.out_dir(self.out)


def plan_record_options(plan: dict, path: Path) -> dict:
    """An embedding folder's plan.json (or manifest.json) as `ecd embed`'s options; not its folder
    (--out) nor its shard (--shard-index, --num-shards)."""
    if plan.get("format") != "ecd-embeddings" or "checkpoint" not in plan:
        raise InputError(f"--config {path}: not the plan of an embedding folder (ecd embed's plan.json)")
    out = {k: plan[k] for k in ("store", "split", "checkpoint")}
    if plan.get("subset"):
        out["subset"] = plan["subset"]
    if plan.get("chunks"):
        out["chunk"] = len(plan["chunks"][0])
    if plan.get("shard", {}).get("batch"):
        out["batch"] = plan["shard"]["batch"]
    return out
