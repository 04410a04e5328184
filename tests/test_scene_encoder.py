"""The transformer encoder (`tiny`, `paper`) embeds a batch of layout-ordered tokens one run of
same-type slots at a time, and falls back to every type's embedding of every token (then the
token's own) when slots mix types. The attention has no positions, so shuffling the tokens within
each sample (which mixes the slots' types across the batch) must give the same latent: the two
paths checked against each other."""

from __future__ import annotations

import itertools

import pytest
import torch
from tokenkit import random_tokens

from model.network import EasyChauffeur, _query_output, slot_runs


def test_per_run_embedding_matches_the_mixed_type_path():
    torch.manual_seed(0)
    enc = EasyChauffeur("tiny", "bicycle").encoder.eval()
    values, mask = random_tokens(10, seed=2)
    assert slot_runs(values, mask) is not None  # layout order: the per-run path
    g = torch.Generator().manual_seed(3)
    perm = torch.stack([torch.randperm(values.shape[1], generator=g) for _ in range(values.shape[0])])  # (B, N)
    shuffled = torch.gather(values, 1, perm[..., None].expand_as(values))
    shuffled_mask = torch.gather(mask, 1, perm)
    assert slot_runs(shuffled, shuffled_mask) is None  # mixed: the fallback
    with torch.no_grad():
        assert torch.allclose(enc(values, mask), enc(shuffled, shuffled_mask), atol=1e-5)


def test_slot_runs_cover_the_slots_in_order():
    values, mask = random_tokens(4, seed=1)
    runs = slot_runs(values, mask)
    assert runs is not None
    assert runs[0][1].start == 0 and runs[-1][1].stop == values.shape[1]
    for (_, a), (_, b) in itertools.pairwise(runs):
        assert a.stop == b.start
    for k, sl in runs:
        kinds = values[:, sl, 0][mask[:, sl]]
        assert bool((kinds == k).all()) if k >= 0 else not bool(mask[:, sl].any())


@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_query_output_matches_torchs_transformer_encoder(preset):
    """The encoder's own layer loop (the last layer for the first token alone) against
    nn.TransformerEncoder on the same layers: the first token's output and every parameter's
    gradient; with dropout, training mode drops (two passes differ) and eval mode does not."""
    torch.manual_seed(5)
    enc = EasyChauffeur(preset, "bicycle").encoder
    b, n, h = 6, 9, enc.norm.normalized_shape[0]
    x = torch.randn(b, n, h)
    pad = torch.rand(b, n) < 0.4
    pad[:, 0] = False  # the query token is never padding
    pad[2, 1:] = True  # a sample with the query alone
    weight = torch.randn(b, h)
    enc.eval()

    def grads(fn):
        enc.zero_grad()
        out = fn()
        (out * weight).sum().backward()
        return out.detach(), {k: p.grad.clone() for k, p in enc.encoder.named_parameters()}

    want, want_g = grads(lambda: enc.encoder(x, src_key_padding_mask=pad)[:, 0])
    got, got_g = grads(lambda: _query_output(enc.encoder.layers, x, pad))
    assert torch.allclose(got, want, atol=1e-5)
    for k in want_g:
        assert torch.allclose(got_g[k], want_g[k], atol=1e-5, rtol=1e-4), k
    if preset == "paper":  # dropout 0.1
        enc.train()
        with torch.no_grad():
            assert not torch.allclose(_query_output(enc.encoder.layers, x, pad), got, atol=1e-4)
