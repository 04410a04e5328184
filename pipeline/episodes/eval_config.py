"""`ecd eval`'s configuration (`EvalConfig`) and how a finished evaluation's config.json reads as
one. No torch here: the CLI builds its options from these fields (pipeline/util/config_cli.py);
pipeline/evaluate.py resolves the planners and settings they name."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from pipeline.store.sharding import WHOLE, Shard
from pipeline.util.defaults import DEFAULT_STORE, DEFAULT_SWEEP_XY, DEFAULT_SWEEP_YAW
from pipeline.util.device import Device, resolve_device
from pipeline.util.input_error import InputError
from sim.choices import Agents, Dynamics, IdmMode, Protocol, RewardForm, ShiftMode
from sim.option_field import opt

SWEEP = "Ego-Shifting sweep (--sweep)"


@dataclass(frozen=True)
class EvalConfig:
    """`ecd eval`: what to evaluate (planners x settings) on which data, and where to write it."""

    store: Path = opt(help="Scenario store.", cli_default=DEFAULT_STORE)
    out: Path = opt(help="Output directory (resumes with the same options).", cli_default=Path("runs/eval"))
    split: str = opt("val", "Split: train, val or test.")
    # reference planner names or checkpoint directories
    planners: tuple[str, ...] = opt(("expert",), "Comma-separated: expert, constant-velocity, idm, checkpoints.")
    # default: each planner's own (expert: delta, others: bicycle)
    dynamics: Dynamics | None = opt(None, "SDC dynamics (default: each planner's own).")
    agents: Agents = opt(Agents.LOG, "Other objects: log (replay) or reactive (IDM).")
    shift: ShiftMode = opt(ShiftMode.NONE, "Ego-Shifting mode.")
    max_xy: float = opt(1.0, "Largest xy shift [m] (default: the paper's LIGHT).")
    max_yaw_deg: float = opt(4.0, "Largest yaw shift [deg] (default: LIGHT).")
    seed: int = opt(0, "Shift seed: the same seed gives every planner the same shifts.")
    sweep: bool = opt(False, "Run the paper's grid of max yaw x max xy; draw sweep.png.", panel=SWEEP)
    sweep_xy: tuple[float, ...] = opt(DEFAULT_SWEEP_XY, "Max xy values [m].", panel=SWEEP)
    sweep_yaw: tuple[float, ...] = opt(DEFAULT_SWEEP_YAW, "Max yaw values [deg].", panel=SWEEP)
    limit: int | None = opt(None, "Only the split's first N scenarios.", min=1)
    batch: int = opt(64, "Scenarios simulated together (does not change results).", min=1)
    device: str = opt("cpu", "auto (cuda when available), cpu or cuda.", cli_type=Device, cli_default=Device.AUTO,
                      convert=resolve_device)  # fmt: skip
    idm: IdmMode = opt(IdmMode.WAYMAX, "Reactive agents: Waymax's IDM conventions or ecd's (docs/sim.md).")
    protocol: Protocol = opt(Protocol.FULL_EPISODE, "full-episode (the published numbers) or end-at-arrival "
                             "(docs/evaluation.md).")  # fmt: skip
    subset: Path | None = opt(None, "A subset manifest: only its scenarios (e.g. PPO's training K).")
    shard: Shard = opt(WHOLE, option=False)  # this process's part of the scenarios (pipeline/store/sharding.py)
    sample: bool = opt(False, "Checkpoints act with a draw of their Beta policy (seeded by --seed), not its mean.")
    sample_std: tuple[float, ...] | None = opt(None, "--sample: IL checkpoints as PPO's il-mean start at this "
                                               "spread (a, k).")  # fmt: skip
    reward: RewardForm | None = opt(None, "Episodes' reward column: the return under this PPO reward form, with "
                                    "its training episode ends (a failure ends bounded's and carl's).")  # fmt: skip

    @property
    def out_dir(self) -> Path:
        """Where this process writes: out, or out/shard-IIIII-of-NNNNN/ for one shard of several."""
        return self.shard.out_dir(self.out)


def run_record_options(record: dict, path: Path) -> dict:
    """A finished evaluation's config.json (EvalPlan.to_dict and its provenance) as `ecd eval`'s
    options: the planners by name, their one shared dynamics (else each its own), and the setting or
    sweep it ran; not its output folder (--out names the new one)."""
    from sim.idm import IdmParams  # the record keeps the IDM's parameters, the option names their set

    if "planners" not in record or "settings" not in record:
        raise InputError(f"--config {path}: not the record of an evaluation (no planners and settings)")
    if "idm" not in record or "protocol" not in record:
        raise InputError(f"--config {path}: an evaluation of an older ecd; run `ecd migrate {path.parent}` first")
    if record.get("shard"):
        raise InputError(f"--config {path}: the record of one shard; give the whole run's options")
    planners, settings = record["planners"], record["settings"]
    dynamics = {p["dynamics"] for p in planners}
    modes = [m for m in IdmMode if asdict(IdmParams.for_mode(m)) == record["idm"]]
    if not modes:
        raise InputError(f"--config {path}: its IDM parameters are neither --idm set's (ecd's IDM of before issue 11)")
    first = settings[0]
    out = {
        "store": record["store"], "split": record["split"], "planners": [p["name"] for p in planners],
        "dynamics": dynamics.pop() if len(dynamics) == 1 else None, "agents": first["agents"],
        "seed": first["seed"], "limit": record["limit"], "sweep": record["sweep"], "idm": modes[0],
        "protocol": record["protocol"], "batch": record.get("batch", 64),
    }  # fmt: skip
    if record["sweep"]:
        out |= {"sweep_xy": sorted({s["max_xy"] for s in settings}),
                "sweep_yaw": sorted({s["max_yaw_deg"] for s in settings})}  # fmt: skip
    else:
        out |= {"shift": first["mode"], "max_xy": first["max_xy"] or 1.0, "max_yaw_deg": first["max_yaw_deg"] or 4.0}
    if "sample_seed" in planners[0]:
        out |= {"sample": True, "sample_std": planners[0]["sample_std"]}
    return out | {k: record[k] for k in ("subset", "reward") if k in record}
