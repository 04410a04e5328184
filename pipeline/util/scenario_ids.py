"""What a scenario id says about its scenario: the network family of a synthetic one (`ecd synth`
names them synth-SPLIT-FAMILY-RUN-WINDOW-K, docs/synth.md); WOMD ids say nothing."""

from __future__ import annotations

import re

_FAMILY = re.compile(r"^synth-(?:train|val|test)-([a-z]+)-")


def family_of(scenario_id: str) -> str | None:
    """The network family of a synthetic scenario id (synth-train-grid-...); None for other ids."""
    m = _FAMILY.match(scenario_id)
    return m.group(1) if m else None
