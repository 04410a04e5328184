"""`Registry`: the rooms a new module joins (reward terms, metrics, planners, record formats).

A dict of entries by name, in registration order, with the two rules every room keeps: `add`
refuses a name already registered with another entry (two modules would disagree on it), and
`load` imports, once, the modules an installed package names in the room's entry-point group.
No dependencies: every floor's rooms use it."""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import entry_points
from typing import Any


class Registry(dict):
    def __init__(self, what: str, group: str | None = None) -> None:
        super().__init__()
        self.what, self.group, self._loaded = what, group, False  # what an entry is, for the refusal

    def add(self, name: str, entry: Any) -> Any:
        if name in self and self[name] != entry:
            raise ValueError(f"{self.what} {name!r} is registered twice")
        self[name] = entry
        return entry

    def load(self) -> Registry:
        """Import the entry-point group's modules (the first time only); the registry."""
        if self.group is not None and not self._loaded:
            self._loaded = True
            for ep in entry_points(group=self.group):
                import_module(ep.value.split(":")[0])
        return self
