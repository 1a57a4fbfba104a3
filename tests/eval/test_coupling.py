"""ER of ∂a/∂v on the tiny policy: the projected Jacobian matches finite differences of the sampled chunk."""

import pytest
import torch

from vampo.eval.coupling import coupling_report, policy_jacobians
from vampo.models.assets import load_shipped_policy
from vampo.models.presets import TINY_POLICY, TINY_VPM


@pytest.fixture(scope="module")
def policy():
    # the shipped (trained) policy: an untrained AGM saturates at the ±1 clamp, where J = 0
    return load_shipped_policy()


def test_projected_jacobian_matches_finite_differences(policy):
    g = torch.Generator().manual_seed(0)
    c, h, w = TINY_VPM.unet.out_channels, TINY_VPM.unet.sample_size, TINY_VPM.unet.sample_size
    first = [torch.randn(1, c, h, w, generator=g) for _ in TINY_POLICY.cameras]
    tokens, goal = policy.text(torch.randn(1, 384, generator=g))
    robot = torch.randn(1, 15, generator=g)
    p = 4
    (jac,) = policy_jacobians(policy, first, tokens, goal, projection_dim=p, seed=0, proprio=robot)
    d_a = TINY_POLICY.agm.chunk * TINY_POLICY.agm.action_dim
    assert jac.shape == (d_a, p)

    feats = policy.features(first, tokens, torch.Generator().manual_seed(0)).float()
    gauss = torch.randn(feats.numel(), p, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    P = torch.linalg.qr(gauss)[0].float()  # the same directions policy_jacobians used

    def a(v):
        with torch.no_grad():
            cond = policy.agm_cond(v, goal, robot)
            return policy.agm.sample(cond, torch.Generator().manual_seed(10_000)).flatten()

    # P's columns are unit vectors over ~4e5 feature dims, so a per-element step of eps/630 ≈ 0.016 is small
    # next to features of order 1 while keeping the float32 differences far above rounding noise.
    eps = 10.0
    scale = float(jac.abs().max())
    assert scale > 0
    for j in range(p):
        d = P[:, j].reshape(feats.shape)
        fd = (a(feats + eps * d) - a(feats - eps * d)) / (2 * eps)
        torch.testing.assert_close(jac[:, j], fd, rtol=0.1, atol=0.1 * scale)  # wrong columns differ by > 0.3
    rep = coupling_report([jac])
    assert 1.0 <= rep["avg_er"] <= p and rep["er_max"] == p
    assert rep["cumulative_spectrum"][-1] == pytest.approx(1.0)
