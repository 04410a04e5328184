"""What a scenario id says about its scenario: the network family of a synthetic one (`ecd synth`
names them synth-SPLIT-FAMILY-RUN-WINDOW-K, docs/synth.md); WOMD ids say nothing."""

from __future__ import annotations

import re

FAMILY_PATTERN = r"^synth-(?:train|val|test)-([a-z]+)-"  # its first group is the family (also for polars' str.extract)
_FAMILY = re.compile(FAMILY_PATTERN)


def family_of(scenario_id: str) -> str | None:
    """The network family of a synthetic scenario id (synth-train-grid-...); None for other ids."""
    m = _FAMILY.match(scenario_id)
    return m.group(1) if m else None
