"""The `fast` preset's late-fusion encoder (model/network.py LateFusionEncoder) against a plain
per-sample, per-token loop written from its definition: each valid token through its type's first
layer and the shared second layer, the elementwise max over the tokens of each type (zeros for a
type without tokens), the fusion MLP and the layer norm."""

from __future__ import annotations

import pytest
import torch
from tokenkit import LAYOUT, random_tokens

from model.network import EasyChauffeur, LateFusionEncoder, compact
from model.presets import PRESETS, Preset
from model.tokens import TOKEN_TYPES


def _reference(enc: LateFusionEncoder, values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    out = []
    th = enc.second.out_features
    for b in range(values.shape[0]):
        pooled = [torch.zeros(th) for _ in TOKEN_TYPES]
        seen = [False] * len(TOKEN_TYPES)
        for n in range(values.shape[1]):
            if not mask[b, n]:
                continue
            k = int(values[b, n, 0])
            x = torch.relu(enc.embed[k](values[b, n, 1:] / enc.scale))
            x = torch.relu(enc.second(x))
            pooled[k] = x if not seen[k] else torch.maximum(pooled[k], x)
            seen[k] = True
        out.append(enc.norm(enc.fuse(torch.cat(pooled))))
    return torch.stack(out)


def test_late_fusion_matches_a_per_token_loop():
    torch.manual_seed(0)
    enc = LateFusionEncoder(PRESETS[Preset.FAST]).eval()
    values, mask = random_tokens(9)
    with torch.no_grad():
        got = enc(values, mask)
        want = _reference(enc, values, mask)
    assert got.shape == (9, PRESETS[Preset.FAST].hidden)
    assert torch.allclose(got, want, atol=1e-5)
    with torch.enable_grad():  # the autograd path (max instead of amax) gives the same values
        assert torch.allclose(enc(values, mask), want, atol=1e-5)


def test_late_fusion_gradients_match_the_per_token_loop():
    """The encoder's own backward (the ReLU folded into the row max) gives the parameters and the
    token values the gradients that autograd computes through the plain loop."""
    torch.manual_seed(4)
    enc = LateFusionEncoder(PRESETS[Preset.FAST])
    values, mask = random_tokens(7, seed=5)
    weight = torch.randn(7, PRESETS[Preset.FAST].hidden)

    def grads(fn):
        enc.zero_grad()
        v = values.clone().requires_grad_()
        (fn(enc, v, mask) * weight).sum().backward()
        return {n: p.grad.clone() for n, p in enc.named_parameters()}, v.grad[..., 1:].clone()

    got, got_v = grads(lambda e, v, m: e(v, m))
    want, want_v = grads(_reference)
    assert got.keys() == want.keys()
    for name in want:
        assert torch.allclose(got[name], want[name], atol=1e-5, rtol=1e-4), name
    assert bool(got_v[~mask].eq(0).all())  # padding gets no gradient
    assert torch.allclose(got_v, want_v, atol=1e-5, rtol=1e-4)


def test_late_fusion_ignores_padding_compaction_and_the_rest_of_the_batch():
    torch.manual_seed(1)
    enc = LateFusionEncoder(PRESETS[Preset.FAST]).eval()
    values, mask = random_tokens(12, seed=3)
    junk = values.clone()
    junk[~mask] = 123.0  # padding values are never read: the mask says what is padding
    junk[..., 0] = torch.where(mask, values[..., 0], junk[..., 0].new_tensor(0.0))  # type 0 under padding
    with torch.no_grad():
        full = enc(values, mask)
        assert torch.allclose(enc(junk, mask), full, atol=1e-6)
        cv, cm = compact(values[4:], mask[4:], LAYOUT)  # fewer slots than the layout's
        assert torch.allclose(enc(cv, cm), full[4:], atol=1e-6)
        assert torch.allclose(enc(values[5:6], mask[5:6]), full[5:6], atol=1e-6)


def test_late_fusion_refuses_slots_whose_type_changes_within_the_batch():
    enc = LateFusionEncoder(PRESETS[Preset.FAST])
    values, mask = random_tokens(3)
    values[1, 0, 0] = float(TOKEN_TYPES["agent"])  # slot 0 holds the ego token in the other samples
    with pytest.raises(ValueError, match="mixed types"):
        enc(values, mask)


def test_fast_model_trains_its_encoder_and_heads():
    """Every parameter of the fast model's encoder gets a gradient from the IL loss, and 50 Adam
    steps on 16 samples halve it."""
    torch.manual_seed(2)
    model = EasyChauffeur("fast", "bicycle")
    values, mask = random_tokens(16)
    target = torch.randn(16, 2) * model.action_scale
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    loss0 = (model(values, mask) - target).abs().mean()
    loss0.backward()
    for name, p in model.encoder.named_parameters():
        assert p.grad is not None and bool(p.grad.abs().sum() > 0), name
    for _ in range(50):
        opt.step()
        opt.zero_grad()
        loss = (model(values, mask) - target).abs().mean()
        loss.backward()
    assert float(loss.detach()) < 0.5 * float(loss0.detach())
