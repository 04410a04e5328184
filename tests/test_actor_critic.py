"""PPO's ActorCritic (pipeline/training/ppo_policy.py): the critics it builds, and its encoding in
runs of similar token counts (`token_buckets`), which must give what one compacted batch gives."""

from __future__ import annotations

import pytest
import torch
from tokenkit import LAYOUT, random_tokens

from model.network import EasyChauffeur, LateFusionEncoder
from pipeline.training import ppo_policy
from pipeline.training.ppo_policy import ActorCritic
from pipeline.util.stage_choices import Critic


@pytest.mark.parametrize("preset", ["tiny", "fast"])
def test_small_critic_is_a_fresh_late_fusion_encoder_of_the_model_latent_size(preset):
    torch.manual_seed(3)
    model = EasyChauffeur(preset, "bicycle", head="policy", beta_param="il-mean")
    policy = ActorCritic(model, LAYOUT, Critic.SMALL)
    assert isinstance(policy.critic_encoder, LateFusionEncoder)
    values, mask = random_tokens(4)
    unit, logp, entropy, value = policy(values, mask)
    assert unit.shape == (4, 2) and logp.shape == entropy.shape == value.shape == (4,)
    value.sum().backward()
    assert all(p.grad is None for p in model.encoder.parameters())  # the value never reaches the policy's encoder
    assert all(p.grad is not None for p in policy.critic_encoder.parameters())


@pytest.mark.parametrize("preset", ["tiny", "fast"])
@pytest.mark.parametrize("critic", [Critic.SEPARATE, Critic.DETACHED, Critic.SMALL])
def test_token_buckets_change_nothing_but_the_padding(preset, critic, monkeypatch):
    """Log-probs, entropies and values of given actions, and their gradients, are those of one
    compacted batch, whatever the number of runs (more runs than samples included)."""
    torch.manual_seed(4)
    values, mask = random_tokens(11, seed=5)
    unit = torch.rand(11, 2).clamp(0.01, 0.99)
    monkeypatch.setattr(ppo_policy, "MIN_RUN", 2)  # runs of 2 samples and more: 5 runs of 11 at most
    outs, grads = [], []
    for buckets in (1, 3, 4, 20):
        torch.manual_seed(6)
        model = EasyChauffeur(preset, "bicycle", dropout=0.0, head="policy", beta_param="il-mean")
        policy = ActorCritic(model, LAYOUT, critic, token_buckets=buckets)
        _, logp, entropy, value = policy(values, mask, unit)
        (logp.sum() + value.sum()).backward()
        outs.append(torch.stack([logp, entropy, value]))
        grads.append(torch.cat([p.grad.flatten() for p in policy.parameters() if p.grad is not None]))
    for out, grad in zip(outs[1:], grads[1:], strict=True):
        assert torch.allclose(out, outs[0], atol=1e-5)
        assert torch.allclose(grad, grads[0], atol=1e-5, rtol=1e-4)


def test_separate_gradient_clipping_keeps_a_large_value_gradient_from_shrinking_the_policys():
    """Policy gradients of norm 0.3 and critic gradients of norm 40, max norm 0.5 (hand-computed):
    `joint` scales both by 0.5 / hypot(0.3, 40); `separate` leaves the policy's alone and scales
    the critic's to 0.5."""
    torch.manual_seed(4)
    model = EasyChauffeur("fast", "bicycle", head="policy", beta_param="il-mean")
    policy = ActorCritic(model, LAYOUT, Critic.SMALL)
    critic = {id(p) for p in ppo_policy.critic_parameters(policy)}
    trained = [p for p in policy.parameters() if p.requires_grad]
    rest = [p for p in trained if id(p) not in critic]
    assert critic and rest and len(critic) + len(rest) == len(trained)

    def set_grads():
        for group, norm in ((rest, 0.3), ([p for p in trained if id(p) in critic], 40.0)):
            n = sum(p.numel() for p in group)
            for p in group:  # every entry equal: the group's norm is `norm`
                p.grad = torch.full_like(p, norm / n**0.5)

    def norm(group):
        return float(torch.linalg.vector_norm(torch.cat([p.grad.flatten() for p in group])))

    critic_group = [p for p in trained if id(p) in critic]
    set_grads()
    ppo_policy.clip_gradients(ppo_policy.clip_groups(policy, "joint"), 0.5)
    scale = 0.5 / (0.3**2 + 40.0**2) ** 0.5
    assert norm(rest) == pytest.approx(0.3 * scale, rel=1e-4)
    assert norm(critic_group) == pytest.approx(40.0 * scale, rel=1e-4)
    set_grads()
    ppo_policy.clip_gradients(ppo_policy.clip_groups(policy, "separate"), 0.5)
    assert norm(rest) == pytest.approx(0.3, rel=1e-4)
    assert norm(critic_group) == pytest.approx(0.5, rel=1e-4)


@pytest.mark.parametrize("preset", ["tiny", "fast"])
def test_the_anchor_kl_is_the_betas_kl_to_the_frozen_start_and_trains_the_policy_alone(preset):
    import copy

    torch.manual_seed(7)
    model = EasyChauffeur(preset, "bicycle", dropout=0.0, head="policy", beta_param="il-mean")
    model.init_spread((0.5, 0.005))
    policy = ActorCritic(model, LAYOUT, Critic.SMALL, anchor=copy.deepcopy(model))
    values, mask = random_tokens(6, seed=8)
    unit = torch.rand(6, 2).clamp(0.01, 0.99)
    *_, kl = policy(values, mask, unit, True)
    assert torch.allclose(kl, torch.zeros(6), atol=1e-5)  # the start is its own anchor
    with torch.no_grad():  # move the policy: its IL head (il-mean's mean) and its spread
        model.il_head[-1].bias += 0.05
        model.policy_head[-1].bias[2:] -= 0.5
    start = EasyChauffeur(preset, "bicycle", dropout=0.0, head="policy", beta_param="il-mean")
    start.load_state_dict(policy.anchor.state_dict())
    v, m = ppo_policy.compact(values, mask, LAYOUT)
    with torch.no_grad():  # the policy's and the start's Betas, each from its own encoder (beta_kl: tested below)
        want = ppo_policy.beta_kl(model.policy(model.encoder(v, m)), start.policy(start.encoder(v, m)))
    _, logp, _, _, kl = policy(values, mask, unit, True)
    assert float(kl.detach().min()) > 1e-4 and torch.allclose(kl, want.sum(-1), rtol=1e-4, atol=1e-6)
    kl.sum().backward()
    assert all(p.grad is None for p in policy.anchor.parameters())  # the anchor stays where it started
    assert model.il_head[-1].bias.grad is not None and float(model.il_head[-1].bias.grad.abs().sum()) > 0
    assert policy(values, mask, unit)[1].shape == logp.shape  # without with_kl: the four outputs as before


def test_the_anchor_kl_of_narrow_betas_does_not_cancel_to_noise():
    # κ ~ 2e4 (an IL start's spread of ~0.004): the closed form subtracts lgamma terms of ~2e5 nats,
    # whose float32 ulp is ~0.02; two Betas one float32 ulp apart have a KL below 1e-9 nats
    torch.manual_seed(3)
    a = 1e4 * (1 + torch.rand(256))
    b = 1e4 * (1 + torch.rand(256))
    p = torch.distributions.Beta(a, b)
    q = torch.distributions.Beta(torch.nextafter(a, a + 1), b)
    kl = ppo_policy.beta_kl(p, q)
    assert kl.dtype == torch.float32 and float(kl.abs().max()) < 1e-6
    # far apart, the closed form: KL(Beta(2, 3) ‖ Beta(3, 2)) = ln B(3, 2) − ln B(2, 3) − ψ(2) + ψ(3)
    # + 0·ψ(5) = ψ(3) − ψ(2) = 1/2 nat
    x, y = torch.tensor([2.0]), torch.tensor([3.0])
    kl = ppo_policy.beta_kl(torch.distributions.Beta(x, y), torch.distributions.Beta(y, x))
    assert float(kl) == pytest.approx(0.5, rel=1e-6)
