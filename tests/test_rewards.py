"""Rewards: the latent-consistency formula in closed form, per frame, pixel, partial batches, the registry."""

import pytest
import torch

from vampo.rewards import (
    REWARDS,
    get_reward,
    latent_consistency,
    latent_consistency_per_frame,
    pixel_consistency,
    register_reward,
)


def _pair(n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 4, 2, 3, 3, generator=g), torch.randn(n, 4, 2, 3, 3, generator=g)


def test_latent_consistency_matches_the_formula_by_hand():
    pred = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0]])
    target = torch.tensor([[1.0, 1.0, 0.0], [0.0, 2.0, 0.0]])
    # row 0: mean|d| = (0 + 1 + 2)/3 = 1, cos = 1/(sqrt(5)·sqrt(2)); row 1: mean|d| = 1/3, cos = 1
    expected = torch.tensor([-1.0 + 1 / (5**0.5 * 2**0.5), -1 / 3 + 1.0])
    torch.testing.assert_close(latent_consistency(pred, target), expected)
    torch.testing.assert_close(
        latent_consistency(pred, target, l1_weight=2.0, cos_weight=0.5),
        torch.tensor([-2.0 + 0.5 / (10**0.5), -2 / 3 + 0.5]),
    )


def test_perfect_prediction_gets_the_maximum_reward_and_shape_is_per_sample():
    pred, target = _pair()
    assert latent_consistency(pred, target).shape == (3,)
    torch.testing.assert_close(latent_consistency(target, target), torch.ones(3))
    assert bool((latent_consistency(pred, target) < 1).all())


def test_per_frame_reward_is_the_reward_of_each_frame():
    pred, target = _pair()
    r = latent_consistency_per_frame(pred, target)
    assert r.shape == (3, 4)
    for f in range(4):
        torch.testing.assert_close(r[:, f], latent_consistency(pred[:, f], target[:, f]))


@pytest.mark.parametrize("n", [1, 5])
def test_partial_batches_work(n):
    pred, target = _pair(n)
    assert latent_consistency(pred, target).shape == (n,)
    assert latent_consistency_per_frame(pred, target).shape == (n, 4)


def test_pixel_reward_decodes_then_compares():
    pred, target = _pair(2)
    decoded = []

    def decode(z):  # (M, C, h, w) → (M, 3, 2h, 2w): a fixed linear "VAE"
        decoded.append(z.shape[0])
        return torch.nn.functional.interpolate(z[:, :1].repeat(1, 3, 1, 1), scale_factor=2)

    r = pixel_consistency(pred, target, decode=decode, chunk=3)
    assert r.shape == (2,)
    assert sum(decoded) == 2 * 2 * 4 and max(decoded) <= 3
    want = latent_consistency(
        decode(pred.flatten(0, 1)).reshape(2, 4, 3, 6, 6), decode(target.flatten(0, 1)).reshape(2, 4, 3, 6, 6)
    )
    torch.testing.assert_close(r, want)
    with pytest.raises(ValueError, match="decode"):
        pixel_consistency(pred, target)


def test_registry_holds_the_builtins_and_user_rewards():
    assert {"latent", "latent_per_frame", "pixel"} <= set(REWARDS)

    @register_reward("neg_mse_test")
    def neg_mse(pred, target, **_):
        return -((pred - target) ** 2).flatten(1).mean(1)

    try:
        assert get_reward("neg_mse_test") is neg_mse
    finally:
        REWARDS.pop("neg_mse_test")
    with pytest.raises(ValueError, match="unknown reward 'nope'"):
        get_reward("nope")


def test_shape_mismatch_is_named():
    with pytest.raises(ValueError, match="target has shape"):
        latent_consistency(torch.zeros(2, 3), torch.zeros(3, 3))
