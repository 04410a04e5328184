"""Subset manifests (`ecd sample` output, or one id per line): reading one, and checking its ids
against a store split (the one check every stage that takes `--subset` makes)."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.util.input_error import InputError


def read_subset(path: Path) -> list[str]:
    """Scenario ids of a subset manifest (JSON with "ids", or one id per line)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: subset manifest not found")
    text = path.read_text()
    try:
        data = json.loads(text)
        ids = data["ids"] if isinstance(data, dict) else data
    except (ValueError, KeyError, TypeError):
        ids = [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    if not ids or not all(isinstance(i, str) for i in ids):
        raise InputError(f"{path}: subset manifest holds no scenario ids")
    return list(ids)


def subset_ids(split_ids: list[str], subset: Path | None, split: str, store: Path) -> list[str]:
    """The split's ids, or the subset manifest's in its own order when given; ids the split lacks
    are refused, naming how many and the first of them."""
    if subset is None:
        return list(split_ids)
    wanted, known = read_subset(subset), set(split_ids)
    missing = [i for i in wanted if i not in known]
    if missing:
        raise InputError(
            f"{subset}: {len(missing)} scenario ids are not in split {split!r} of {store} (first: {missing[0]!r})"
        )
    return wanted
