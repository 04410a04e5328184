"""PPO's minibatch loss (pipeline/training/ppo_loss.py) against a hand-worked minibatch and a plain
Python loop over samples: clipped and unclipped samples of both advantage signs, advantage
normalisation on and off, the value loss clipped and not, the value warm-up (policy_on 0)."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.training.ppo_loss import ppo_loss

CLIP, ENT_COEF, VALUE_COEF = 0.2, 0.01, 0.5

# Six samples, one of each case (clip 0.2: r is clipped to [0.8, 1.2]):
#   0: r 1.5, A +2  above the range, A > 0: the clipped term -A·1.2 = -2.4 beats -A·r = -3.0
#   1: r 0.5, A -1  below the range, A < 0: the clipped term -A·0.8 = 0.8 beats -A·r = 0.5
#   2: r 1.1, A +1  inside: -1.1 either way
#   3: r 0.9, A -2  inside: 1.8 either way
#   4: r 1.5, A -1  above the range, A < 0: the unclipped -A·r = 1.5 beats -A·1.2 = 1.2 (pessimism)
#   5: r 0.5, A +2  below the range, A > 0: the unclipped -A·r = -1.0 beats -A·0.8 = -1.6
RATIO = [1.5, 0.5, 1.1, 0.9, 1.5, 0.5]
ADV = [2.0, -1.0, 1.0, -2.0, -1.0, 2.0]
OLD_LOGP = [-1.0, -0.5, -2.0, -0.2, -1.5, -0.7]
OLD_VALUE = [1.0, 0.0, 2.0, -1.0, 0.5, 0.0]
NEW_VALUE = [1.5, -0.3, 2.1, -1.0, 0.0, 0.4]
RETURNS = [2.0, 0.0, 2.0, -2.0, 1.0, 0.1]
ENTROPY = [0.5, 1.0, -0.5, 2.0, 0.0, 1.0]


def _tensors(adv=ADV):
    f = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
    old_logp = f(OLD_LOGP)
    new_logp = old_logp + f([math.log(r) for r in RATIO])
    return new_logp, old_logp, f(adv), f(NEW_VALUE), f(OLD_VALUE), f(RETURNS), f(ENTROPY)


def _loss(*, norm_adv=False, clip_value=None, policy_on=1.0, adv=ADV):
    return ppo_loss(*_tensors(adv), clip=CLIP, clip_value=clip_value, norm_adv=norm_adv, ent_coef=ENT_COEF,
                    value_coef=VALUE_COEF, policy_on=policy_on)  # fmt: skip


def test_the_hand_worked_minibatch():
    out = _loss().floats()
    # policy: mean of max(-A·r, -A·clip(r)) = (-2.4 + 0.8 - 1.1 + 1.8 + 1.5 - 1.0) / 6 = -0.4 / 6
    assert out["pg_loss"] == pytest.approx(-0.4 / 6, abs=1e-6)
    # value: 0.5 · mean (V - R)² = 0.5 · (0.25 + 0.09 + 0.01 + 1 + 1 + 0.09) / 6 = 0.5 · 2.44 / 6
    assert out["value_loss"] == pytest.approx(0.5 * 2.44 / 6, abs=1e-6)
    # entropy: (0.5 + 1 - 0.5 + 2 + 0 + 1) / 6 = 4 / 6
    assert out["entropy"] == pytest.approx(4 / 6, abs=1e-6)
    # total: 1 · (-0.4/6 - 0.01 · 4/6) + 0.5 · 0.5 · 2.44/6 = -0.0666667 - 0.0066667 + 0.1016667 = 0.0283333
    assert out["total"] == pytest.approx(0.0283333, abs=1e-6)
    # approx-KL: mean of (r - 1) - ln r: 2·(0.5 - ln 1.5) + 2·(-0.5 + ln 2) + (0.1 - ln 1.1) + (-0.1 + ln(1/0.9))
    #   = 2·0.0945349 + 2·0.1931472 + 0.0046898 + 0.0053605 = 0.5854145; / 6 = 0.0975691
    assert out["approx_kl"] == pytest.approx(0.0975691, abs=1e-6)
    # clip fraction: |r - 1| > 0.2 for samples 0, 1, 4, 5: 4 / 6
    assert out["clipfrac"] == pytest.approx(4 / 6, abs=1e-6)


def test_the_hand_worked_minibatch_with_its_variants():
    # clip_value 0.2: V clipped to V0 ± 0.2 = (1.2, -0.2, 2.1, -1.0, 0.3, 0.2); (Vc - R)² = (0.64, 0.04,
    # 0.01, 1, 0.49, 0.01); the larger per sample (0.64, 0.09, 0.01, 1, 1, 0.09) sum to 2.83: 0.5 · 2.83 / 6
    assert _loss(clip_value=0.2).floats()["value_loss"] == pytest.approx(0.5 * 2.83 / 6, abs=1e-6)
    # norm_adv: A has mean 1/6 and (unbiased) std √(534/36/5) = 1.7224014, so A' = (A - 1/6) / 1.7224014 =
    # (1.0644054, -0.6773489, 0.4838206, -1.2579336, -0.6773489, 1.0644054); max(-A'·r, -A'·clip(r)) =
    # (-1.2772864, 0.5418791, -0.5322027, 1.1321403, 1.0160233, -0.5322027), mean 0.0580585
    assert _loss(norm_adv=True).floats()["pg_loss"] == pytest.approx(0.0580585, abs=1e-6)
    # policy_on 0 (value warm-up): the total is the weighted value loss alone, 0.5 · 0.5 · 2.44 / 6
    off = _loss(policy_on=0.0).floats()
    assert off["total"] == pytest.approx(0.25 * 2.44 / 6, abs=1e-6)
    assert off["pg_loss"] == pytest.approx(-0.4 / 6, abs=1e-6)  # still computed (and logged)


def _reference(adv, *, norm_adv, clip_value, policy_on):
    """Every term by a plain loop over samples, in Python floats."""
    n = len(adv)
    if norm_adv and n > 1:
        mean = sum(adv) / n
        std = math.sqrt(sum((a - mean) ** 2 for a in adv) / (n - 1))
        adv = [(a - mean) / (std + 1e-8) for a in adv]
    pg = value = ent = kl = clipped = 0.0
    for i in range(n):
        r = RATIO[i]
        pg += max(-adv[i] * r, -adv[i] * min(max(r, 1 - CLIP), 1 + CLIP)) / n
        err = (NEW_VALUE[i] - RETURNS[i]) ** 2
        if clip_value is not None:
            vc = OLD_VALUE[i] + min(max(NEW_VALUE[i] - OLD_VALUE[i], -clip_value), clip_value)
            err = max(err, (vc - RETURNS[i]) ** 2)
        value += 0.5 * err / n
        ent += ENTROPY[i] / n
        kl += ((r - 1) - math.log(r)) / n
        clipped += (abs(r - 1) > CLIP) / n
    total = policy_on * (pg - ENT_COEF * ent) + VALUE_COEF * value
    return {
        "pg_loss": pg,
        "value_loss": value,
        "entropy": ent,
        "total": total,
        "approx_kl": kl,
        "clipfrac": clipped,
        "anchor_kl": 0.0,
    }  # fmt: skip  (no anchor: the anchor test below adds one)


@pytest.mark.parametrize("policy_on", [0.0, 1.0])
@pytest.mark.parametrize("clip_value", [None, 0.2, 10.0])
@pytest.mark.parametrize("norm_adv", [False, True])
def test_every_term_matches_a_loop_over_samples(norm_adv, clip_value, policy_on):
    out = _loss(norm_adv=norm_adv, clip_value=clip_value, policy_on=policy_on).floats()
    ref = _reference(ADV, norm_adv=norm_adv, clip_value=clip_value, policy_on=policy_on)
    assert out.keys() == ref.keys()
    for name in ref:
        assert out[name] == pytest.approx(ref[name], rel=1e-5, abs=1e-6), name


def test_a_wide_value_clip_is_no_clip_and_scaled_advantages_normalise_alike():
    assert _loss(clip_value=10.0).floats()["value_loss"] == pytest.approx(_loss().floats()["value_loss"], abs=1e-7)
    scaled = [3.0 * a + 5.0 for a in ADV]  # normalisation removes shift and scale
    assert _loss(norm_adv=True, adv=scaled).floats()["pg_loss"] == pytest.approx(
        _loss(norm_adv=True).floats()["pg_loss"], abs=1e-6
    )


def test_one_sample_is_not_normalised():
    one = ppo_loss(*(t[:1] for t in _tensors()), clip=CLIP, clip_value=None, norm_adv=True, ent_coef=ENT_COEF,
                   value_coef=VALUE_COEF, policy_on=1.0)  # fmt: skip
    assert one.pg_loss.item() == pytest.approx(-2.4, abs=1e-6)  # -A·clip(r) = -2 · 1.2, A left as it is


def test_only_the_total_carries_the_gradient_to_the_network():
    new_logp, old_logp, adv, new_value, old_value, returns, entropy = _tensors()
    new_logp.requires_grad_(True)
    new_value.requires_grad_(True)
    entropy.requires_grad_(True)
    out = ppo_loss(new_logp, old_logp, adv, new_value, old_value, returns, entropy, clip=CLIP, clip_value=None,
                   norm_adv=False, ent_coef=ENT_COEF, value_coef=VALUE_COEF, policy_on=1.0)  # fmt: skip
    assert out.total.requires_grad and not out.approx_kl.requires_grad and not out.clipfrac.requires_grad
    out.total.backward()
    # d total / d V_i = value_coef · (V_i - R_i) / n; d total / d H_i = -ent_coef / n
    expected = [VALUE_COEF * (v - r) / 6 for v, r in zip(NEW_VALUE, RETURNS, strict=True)]
    assert new_value.grad.tolist() == pytest.approx(expected, abs=1e-6)
    assert entropy.grad.tolist() == pytest.approx([-ENT_COEF / 6] * 6, abs=1e-7)
    # clipped samples whose clipped term wins (0, 1) get no policy gradient; the others -A_i·r_i / n
    expected_logp = [0.0 if i in (0, 1) else -ADV[i] * RATIO[i] / 6 for i in range(6)]
    assert new_logp.grad.tolist() == pytest.approx(expected_logp, abs=1e-6)


def test_the_anchor_term_adds_its_weighted_mean_kl_only_when_the_policy_trains():
    kl = torch.tensor([0.0, 0.1, 0.2, 0.3, 0.4, 0.2])  # mean 0.2
    plain = _loss().floats()
    assert plain["anchor_kl"] == 0.0
    args = {"clip": CLIP, "clip_value": None, "norm_adv": False, "ent_coef": ENT_COEF, "value_coef": VALUE_COEF}
    out = ppo_loss(*_tensors(), **args, policy_on=1.0, anchor_kl=kl, anchor_coef=0.5).floats()
    assert out["anchor_kl"] == pytest.approx(0.2, abs=1e-7)
    assert out["total"] == pytest.approx(plain["total"] + 0.5 * 0.2, abs=1e-6)  # 0.0283333 + 0.1
    warm = ppo_loss(*_tensors(), **args, policy_on=0.0, anchor_kl=kl, anchor_coef=0.5).floats()
    assert warm["total"] == pytest.approx(_loss(policy_on=0.0).floats()["total"], abs=1e-7)  # the value warm-up
