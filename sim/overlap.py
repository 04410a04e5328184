"""Oriented-box geometry: corners and the separating-axis overlap test (SPEC §2, collision).

Boxes overlap iff no edge normal of either box separates their projections; boxes that only
touch (projections meeting at a point) do not overlap (strict > 0). Batched over any leading
shape; works on CPU or CUDA tensors.
"""

from __future__ import annotations

import torch

# Corner signs in (length, width) units, counter-clockwise from front-left.
_CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))


def box_corners(x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor, length: torch.Tensor, width: torch.Tensor):
    """Corners (..., 4, 2) of boxes centred at (x, y) [m] with heading yaw [rad] and size [m]."""
    signs = torch.tensor(_CORNER_SIGNS, dtype=x.dtype, device=x.device)  # (4, 2)
    lx = signs[:, 0] * (0.5 * length)[..., None]  # (..., 4)
    ly = signs[:, 1] * (0.5 * width)[..., None]
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    return torch.stack([x[..., None] + lx * c - ly * s, y[..., None] + lx * s + ly * c], dim=-1)


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(...,) bool: boxes with corners a, b (..., 4, 2) overlap with positive area."""
    edges = torch.cat([a[..., 1:3, :] - a[..., 0:2, :], b[..., 1:3, :] - b[..., 0:2, :]], dim=-2)  # (..., 4, 2)
    axes = torch.stack([-edges[..., 1], edges[..., 0]], dim=-1)  # edge normals
    pa = axes @ a.transpose(-1, -2)  # (..., 4 axes, 4 corners)
    pb = axes @ b.transpose(-1, -2)
    separated = (pa.amax(-1) <= pb.amin(-1)) | (pb.amax(-1) <= pa.amin(-1))  # (..., 4)
    return ~separated.any(-1)


def overlapping_objects(xy: torch.Tensor, yaw: torch.Tensor, length: torch.Tensor, width: torch.Tensor, valid):
    """(B, A) bool: the valid object overlaps another valid object (xy (B, A, 2), others (B, A)).

    A bounding-circle test (necessary for overlap) selects the candidate pairs; the separating
    axis test runs only on those.
    """
    b, a = valid.shape
    radius = 0.5 * torch.hypot(length, width)
    dist = torch.linalg.vector_norm(xy[:, :, None] - xy[:, None, :], dim=-1)
    pair = valid[:, :, None] & valid[:, None, :] & (dist < radius[:, :, None] + radius[:, None, :])
    pair &= torch.triu(torch.ones(a, a, dtype=torch.bool, device=xy.device), diagonal=1)[None]
    bi, i, j = torch.nonzero(pair, as_tuple=True)
    corners = box_corners(xy[..., 0], xy[..., 1], yaw, length, width)
    hit = boxes_overlap(corners[bi, i], corners[bi, j])
    out = torch.zeros(b * a, dtype=torch.bool, device=xy.device)
    out[(bi * a + i)[hit]] = True
    out[(bi * a + j)[hit]] = True
    return out.view(b, a)
