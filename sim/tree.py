"""The one walk over tensor trees: frozen dataclasses whose fields are tensors, nested trees or
other values (ids, numbers), as the simulator's scenarios, states and static tensors are.

`tree_map(fn, tree, *others)` rebuilds a tree with fn applied to its tensor leaves (with the leaves
at the same place of `others`, trees of the same shape: `tree_map(torch.where..., a, b)`); other
values come through from `tree` unchanged. `tree_items` lists (dotted name, tensor) in field order,
`tree_leaves` the tensors alone. A bare tensor is a tree of one leaf (named "").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, is_dataclass, replace
from typing import Any, TypeVar

import torch

T = TypeVar("T")


def _walk(fn: Callable[..., Any], tree: Any, others: tuple, name: str | None) -> Any:
    """The recursion: fn(name, leaf, *other leaves) at each tensor (name None: not tracked)."""
    if isinstance(tree, torch.Tensor):
        return fn(name, tree, *others)
    if not (is_dataclass(tree) and not isinstance(tree, type)):
        return tree
    changes = {}
    for f in fields(tree):
        if not f.init:
            continue
        sub = None if name is None else (f"{name}.{f.name}" if name else f.name)
        changes[f.name] = _walk(fn, getattr(tree, f.name), tuple(getattr(o, f.name) for o in others), sub)
    return replace(tree, **changes)


def tree_map(fn: Callable[..., torch.Tensor], tree: T, *others: Any) -> T:
    """`tree` rebuilt with fn(leaf, *the leaves of `others` at the same place) at every tensor."""
    return _walk(lambda _, *leaves: fn(*leaves), tree, others, None)


def tree_items(tree: Any) -> list[tuple[str, torch.Tensor]]:
    """(dotted field name, tensor) of every leaf, in field order: `edges.points.xyz`."""
    out: list[tuple[str, torch.Tensor]] = []

    def keep(name: str, leaf: torch.Tensor) -> torch.Tensor:
        out.append((name, leaf))
        return leaf

    _walk(keep, tree, (), "")
    return out


def tree_leaves(tree: Any) -> list[torch.Tensor]:
    """The tensors of a tree, in field order."""
    return [leaf for _, leaf in tree_items(tree)]
