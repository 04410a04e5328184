"""Reshaping scenario batches: select/tile scenarios, fit object slots to a fixed count.

Fixed shapes matter where batches are mixed or swapped (PPO's per-scenario resets, benchmarks
with a set number of object slots). Padding adds invalid slots (valid = False, id/type = -1).
"""

from __future__ import annotations

from dataclasses import replace

import torch

from sim.scenario import ObjectMeta, Scenario, Trajectory
from sim.tree import tree_map


def select(sc: Scenario, index: torch.Tensor, suffix: bool = False) -> Scenario:
    """Scenarios `index` (N,) of the batch (repeats allowed; suffix=True makes repeated ids unique)."""
    idx = index.to(sc.device)
    ids = [sc.scenario_id[i] for i in index.tolist()]
    if suffix:
        ids = [f"{sid}#{k}" for k, sid in enumerate(ids)]
    out = tree_map(lambda t: t.index_select(0, idx) if t.dim() > 0 else t, replace(sc, scenario_id=()))
    return replace(out, scenario_id=tuple(ids))


def tile(sc: Scenario, batch: int) -> Scenario:
    """A batch of `batch` scenarios cycling through sc's (ids made unique)."""
    return select(sc, torch.arange(batch) % sc.batch_size, suffix=True)


def fit_objects(sc: Scenario, slots: int) -> Scenario:
    """Exactly `slots` object slots: padded with invalid slots, or cut to the SDC plus the objects
    nearest to it at the current step (then the SDC is slot 0)."""
    a = sc.log.valid.shape[1]
    if slots >= a:
        return pad_objects(sc, slots)
    b = torch.arange(sc.batch_size, device=sc.device)
    sdc = sc.objects.sdc_index
    t = 10
    here = sc.log.xyz[b, :, t, :2]  # (B, A, 2)
    dist = torch.linalg.vector_norm(here - here[b, sdc][:, None], dim=-1)
    dist = torch.where(sc.log.valid[:, :, t], dist, dist.new_tensor(float("inf")))
    dist[b, sdc] = -1.0  # the SDC first
    order = torch.argsort(dist, dim=1, stable=True)[:, :slots]  # (B, slots)

    def take(t: torch.Tensor) -> torch.Tensor:
        idx = order.view(*order.shape, *([1] * (t.dim() - 2))).expand(-1, -1, *t.shape[2:])
        return torch.gather(t, 1, idx)

    log = tree_map(take, sc.log)
    objects = tree_map(lambda t: take(t) if t.dim() > 1 else t, replace(sc.objects, sdc_index=torch.zeros_like(sdc)))
    return replace(sc, log=log, objects=objects)


def pad_objects(sc: Scenario, slots: int) -> Scenario:
    """Pad the object axis to `slots` (>= current)."""
    a = sc.log.valid.shape[1]
    if slots < a:
        raise ValueError(f"cannot pad {a} object slots down to {slots}")
    extra = slots - a

    def pad(t: torch.Tensor, fill=0) -> torch.Tensor:
        shape = list(t.shape)
        shape[1] = extra
        return torch.cat([t, torch.full(shape, fill, dtype=t.dtype, device=t.device)], dim=1)

    log = tree_map(pad, sc.log)
    assert isinstance(log, Trajectory)
    o = sc.objects
    objects = ObjectMeta(
        object_id=pad(o.object_id, -1), object_type=pad(o.object_type, -1), is_sdc=pad(o.is_sdc),
        tracks_to_predict=pad(o.tracks_to_predict), objects_of_interest=pad(o.objects_of_interest),
        slot_valid=pad(o.slot_valid), sdc_index=o.sdc_index,
    )  # fmt: skip
    return replace(sc, log=log, objects=objects)
