"""sim/tree.py: the one walk over tensor trees (map over one or several trees, named leaves)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sim.tree import tree_items, tree_leaves, tree_map


@dataclass(frozen=True)
class Inner:
    a: torch.Tensor
    b: torch.Tensor


@dataclass(frozen=True)
class Outer:
    name: tuple[str, ...]  # not a tensor: comes through unchanged
    x: torch.Tensor
    inner: Inner
    scale: float = 2.0


def _tree(offset: float = 0.0) -> Outer:
    return Outer(("s0", "s1"), torch.tensor([1.0, 2.0]) + offset,
                 Inner(torch.tensor([[3, 4], [5, 6]]) + int(offset), torch.tensor([True, False])))  # fmt: skip


def test_map_rebuilds_the_tree_and_passes_other_values_through():
    tree = _tree()
    out = tree_map(lambda t: t[:1], tree)
    assert isinstance(out, Outer) and isinstance(out.inner, Inner)
    assert out.name == ("s0", "s1") and out.scale == 2.0
    assert out.x.tolist() == [1.0] and out.inner.a.tolist() == [[3, 4]] and out.inner.b.tolist() == [True]
    assert tree.x.tolist() == [1.0, 2.0]  # the input is left as it was


def test_map_over_several_trees_pairs_the_leaves_at_the_same_place():
    a, b = _tree(), _tree(10.0)
    mask = torch.tensor([True, False])
    out = tree_map(lambda u, v: torch.where(mask.view(-1, *([1] * (u.dim() - 1))), u, v), a, b)
    assert out.x.tolist() == [1.0, 12.0]
    assert out.inner.a.tolist() == [[3, 4], [15, 16]]
    assert out.inner.b.tolist() == [True, False]
    put = tree_map(lambda u, v: u.index_copy(0, torch.tensor([1]), v[:1]), a, b)
    assert put.x.tolist() == [1.0, 11.0] and put.name == a.name


def test_items_name_every_leaf_by_its_dotted_path_in_field_order():
    tree = _tree()
    items = tree_items(tree)
    assert [k for k, _ in items] == ["x", "inner.a", "inner.b"]
    assert all(v is getattr_path(tree, k) for k, v in items)
    assert [id(t) for t in tree_leaves(tree)] == [id(v) for _, v in items]


def test_a_bare_tensor_is_one_leaf_and_other_values_none():
    t = torch.zeros(3)
    assert tree_leaves(t) == [t] and tree_items(t) == [("", t)]
    assert tree_map(lambda u: u + 1, t).tolist() == [1.0, 1.0, 1.0]
    assert tree_leaves((t, t)) == [] and tree_map(lambda u: u + 1, 5) == 5


def getattr_path(tree, path: str):
    for part in path.split("."):
        tree = getattr(tree, part)
    return tree
