"""Random observation tokens in a small fixed layout, for encoder tests."""

from __future__ import annotations

import torch

from model.tokens import TOKEN_TYPES, TokenLayout

LAYOUT = TokenLayout(max_route=3, max_road=4, max_agents=5)


def random_tokens(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Random tokens in LAYOUT's slots: each type's valid tokens first, a random count per sample
    (some samples without any token of a type), zeros and mask False elsewhere."""
    g = torch.Generator().manual_seed(seed)
    values = torch.zeros(batch, LAYOUT.num_tokens, 7)
    mask = torch.zeros(batch, LAYOUT.num_tokens, dtype=torch.bool)
    for name, sl in LAYOUT.slices().items():
        width = sl.stop - sl.start
        count = torch.randint(0, width + 1, (batch,), generator=g)
        count[0] = width  # every slot valid somewhere
        if name == "ego":
            count[:] = 1
        on = torch.arange(width)[None] < count[:, None]  # (B, width)
        vals = torch.randn(batch, width, 6, generator=g) * 10.0
        values[:, sl, 0] = float(TOKEN_TYPES[name])
        values[:, sl, 1:] = vals
        values[:, sl] *= on[..., None]
        mask[:, sl] = on
    return values, mask
