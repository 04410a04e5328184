"""`ecd migrate PATH...`: bring folders written by an older ecd to the current record formats.

The readers read the current formats only. A folder in an older one is refused with one line that
names this command, which rewrites its records atomically and loses nothing:

- a **checkpoint** (`config.json` with format ecd-checkpoint) whose record names its
  `action_space` (bicycle, waypoints) instead of its `dynamics` (bicycle, delta);
- an **evaluation** (`ecd eval`'s `config.json`, planners and settings) that does not record its
  IDM parameters (ecd's IDM before issue 11, `sim.idm.legacy_params`) or its protocol
  (end-at-arrival before issue 16), or whose episodes have no `planner_spec` column (the planner
  as the run named it, from the record's planners by label);
- a **quickstart** (`quickstart.json`) whose scale has no `il_recipe` (the paper's, before issue
  39) or that has no calibration (made on the reference machine before issue 27: its rates are the
  reference ones, its cost 0 s).

A quickstart made before it recorded the paths its stages were given (their records hold paths
relative to the folder it was run from) cannot be brought forward: it is refused here and by
`ecd quickstart` (start a new --out). Every folder under PATH with such a record is migrated;
a folder already current is left untouched (migrating twice changes nothing). Fingerprints do not
change: each migration writes what the older format meant, which the fingerprints never held.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.util.atomic import atomic_path, write_json_atomic
from pipeline.util.input_error import InputError

CHECKPOINT_FORMAT = "ecd-checkpoint"
ACTION_SPACES = {"bicycle": "bicycle", "waypoints": "delta"}  # checkpoint format 1 before `dynamics`


@dataclass(frozen=True)
class MigrateConfig:
    paths: tuple[Path, ...]
    dry_run: bool = False  # say what would change, change nothing


def run(cfg: MigrateConfig) -> list[str]:
    """Migrate every record under the paths; one line per change (none: all current)."""
    changes: list[str] = []
    for root in cfg.paths:
        root = Path(root)
        if not root.exists():
            raise InputError(f"{root}: no such file or folder")
        records = [root] if root.is_file() else sorted(root.rglob("*.json"))
        for path in records:
            if path.name == "config.json":
                changes += _config(path, cfg.dry_run)
            elif path.name == "quickstart.json":
                changes += _quickstart(path, cfg.dry_run)
    return changes


def _read(path: Path) -> dict | None:
    try:
        value = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def _config(path: Path, dry_run: bool) -> list[str]:
    record = _read(path)
    if record is None:
        return []
    if record.get("format") == CHECKPOINT_FORMAT:
        return _checkpoint(path, record, dry_run)
    if "planners" in record and "settings" in record:
        return _evaluation(path, record, dry_run)
    return []


def _checkpoint(path: Path, record: dict, dry_run: bool) -> list[str]:
    if "action_space" not in record:
        return []
    space = record.pop("action_space")
    if space not in ACTION_SPACES:
        raise InputError(f"{path}: unknown action space {space!r}; not a checkpoint ecd wrote")
    record["dynamics"] = ACTION_SPACES[space]
    if not dry_run:
        write_json_atomic(path, record)
    return [f"{path}: action_space {space} -> dynamics {record['dynamics']}"]


def _evaluation(path: Path, record: dict, dry_run: bool) -> list[str]:
    from sim.idm import legacy_params  # (imports torch: only for an evaluation to migrate)

    changes = []
    if "idm" not in record:
        record["idm"] = asdict(legacy_params())
        changes.append(f"{path}: idm: ecd's IDM before issue 11 (legacy_params)")
    if "protocol" not in record:
        record["protocol"] = "end-at-arrival"
        changes.append(f"{path}: protocol: end-at-arrival (before issue 16)")
    specs = {p.get("label"): p["name"] for p in record["planners"]}
    tables = [path.parent / "episodes.parquet", *sorted((path.parent / "runs").glob("*/episodes.parquet"))]
    for table_path in (t for t in tables if t.is_file()):
        if "planner_spec" in pq.read_schema(table_path).names:  # current: only the footer is read
            continue
        table = pq.read_table(table_path)
        names = [specs.get(p, p) for p in table.column("planner").to_pylist()]
        at = table.column_names.index("planner") + 1
        table = table.add_column(at, "planner_spec", pa.array(names, pa.string()))
        changes.append(f"{table_path}: planner_spec from the record's planners")
        if not dry_run:
            with atomic_path(table_path) as tmp:
                pq.write_table(table, tmp)
    if changes and not dry_run:  # the config last: a migration killed before it finds the rest to do again
        write_json_atomic(path, record)
    return changes


def _quickstart(path: Path, dry_run: bool) -> list[str]:
    from pipeline.workflows.costs import CALIBRATION_REFERENCE
    from pipeline.workflows.quickstart_plan import QuickScale

    record = _read(path)
    if record is None or "scale" not in record or "budget_minutes" not in record:
        return []
    if "paths" not in record:
        raise InputError(f"{path.parent}: a quickstart made before ecd recorded its paths (its stages' records hold "
                         "paths relative to where it ran); it cannot be migrated: start a new --out")  # fmt: skip
    changes = []
    if "il_recipe" not in record["scale"]:
        record["scale"] = {**record["scale"], "il_recipe": "paper"}
        changes.append(f"{path}: scale.il_recipe: paper (before issue 39)")
    if "calibration" not in record:
        record["calibration"] = {"device": record.get("device", "cpu"), **CALIBRATION_REFERENCE,
                                 "ppo_envs": QuickScale().ppo_envs, "seconds": 0.0}  # fmt: skip
        changes.append(f"{path}: calibration: the reference machine's rates (uncalibrated, before issue 27)")
    if changes and not dry_run:
        write_json_atomic(path, record)
    return changes


def report(changes: list[str], dry_run: bool) -> str:
    if not changes:
        return "nothing to migrate: every record is current"
    head = "would change" if dry_run else "migrated"
    return "\n".join([*changes, f"{head} {len(changes)} record(s)"])
