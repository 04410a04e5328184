"""`ecd synth`: WOMD-format TFRecords from SUMO traffic on generated networks (pipeline/synth/).

The output folder follows the output-folder rule (pipeline/util/outdir.py): DIR/synth.json
records the fingerprint of the configuration (counts, families, seed, windows; not the folder's
own path) before anything is generated. A re-run with the same configuration says the data is
current, or makes it again when it is missing, was interrupted, or was made by another ecd (the
same configuration; a synthetic split has no partial state to resume); one with another
configuration, or into a non-empty folder that is not synthetic data, is refused with one line.
Folders made before synth.json existed are recognised by their summary.json.

The embedded default data that `ecd ingest` uses when it is given no source: pipeline/synth/default_data.py
(ecd owns that folder and regenerates it when stale, outside this rule).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from pipeline.synth.generate import SPLIT_CODES, SUMMARY, SynthConfig, summary_table, synth, synth_fingerprint
from pipeline.synth.sumo import sumo_binary
from pipeline.util.atomic import write_json_atomic
from pipeline.util.input_error import InputError
from pipeline.util.outdir import claim_output_dir
from pipeline.util.progress import Progress
from pipeline.util.provenance import fingerprint

MARKER = "synth.json"
WHAT = "synthetic data"


@dataclass(frozen=True)
class SynthStageConfig:
    synth: SynthConfig
    workers: int = 2  # worker processes (the output is identical for any count)


def _configuration(config: dict) -> dict:
    """What a folder's fingerprint covers: the configuration without the folder's own path."""
    return {k: v for k, v in config.items() if k != "out"}


def folder_key(cfg: SynthConfig) -> str:
    return fingerprint({"synth": _configuration(cfg.to_dict())})


def _record(out: Path) -> dict | None:
    """The configuration of the data summary.json says `out` holds (None: no readable summary)."""
    summary = _read(out / SUMMARY)
    config = summary.get("config") if isinstance(summary, dict) else None
    if not isinstance(config, dict) or not {"train", "val", "families", "seed"} <= config.keys():
        return None
    return _configuration(config)


def _read(path: Path) -> object:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".ecd-write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(f"{out}: output directory is not writable ({exc.strerror})") from None


def claim(cfg: SynthConfig) -> bool:
    """Claim cfg.out for this configuration (the output-folder rule); returns whether it already
    holds it, current or not. Refuses another configuration's folder and foreign contents."""
    out = Path(cfg.out)
    cfg.validate()
    sumo_binary("sumo")  # a missing SUMO before anything is written
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and does not hold {WHAT} of ecd; choose another --out")
    _writable(out)
    made = _record(out)
    if made is not None:  # the marker follows what the folder holds (a folder older than synth.json
        # too, or one `ecd ingest`/the quickstart regenerated with another configuration since)
        record = {"fingerprint": fingerprint({"synth": made}), "config": made}
        if _read(out / MARKER) != record:
            write_json_atomic(out / MARKER, record)
    key = folder_key(cfg)
    held = claim_output_dir(out, MARKER, key, WHAT)
    if not held:
        write_json_atomic(out / MARKER, {"fingerprint": key, "config": _configuration(cfg.to_dict())})
    return held


def is_current(cfg: SynthConfig) -> bool:
    """synth_is_current, wherever the folder was made: synth()'s fingerprint names the folder it
    wrote, so a folder moved since is checked against its configuration with that name."""
    out = Path(cfg.out)
    try:
        summary = json.loads((out / SUMMARY).read_text())
        made_in = Path(summary["config"]["out"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
    files = all((out / f"{split}.tfrecord").is_file() for split in SPLIT_CODES)
    return files and summary.get("fingerprint") == synth_fingerprint(replace(cfg, out=made_in))


def run(cfg: SynthStageConfig, progress: Progress | None = None) -> str:
    """Generate the data (or find it current); returns the summary table."""
    claim(cfg.synth)
    if is_current(cfg.synth):
        table = summary_table(json.loads((Path(cfg.synth.out) / SUMMARY).read_text()))
        return f"{cfg.synth.out}: current (made by this configuration); nothing to do\n{table}"
    return summary_table(synth(cfg.synth, workers=cfg.workers, progress=progress))
