import math

import numpy as np
import pytest
import torch
from torch import nn

from vampo.analysis import (
    action_feature_jacobian,
    cumulative_spectrum,
    effective_rank,
    entropy_effective_rank,
    er_summary,
)


def test_known_matrix_singular_values_3_1_0():
    j = torch.diag(torch.tensor([3.0, 1.0, 0.0]))
    assert effective_rank(j) == pytest.approx(1.6)  # (3 + 1)² / (9 + 1)
    p = np.array([0.75, 0.25])
    assert entropy_effective_rank(j) == pytest.approx(math.exp(-(p * np.log(p)).sum()))
    np.testing.assert_allclose(cumulative_spectrum(j), [0.75, 1.0, 1.0])


def test_rotations_do_not_change_effective_rank():
    q1, _ = torch.linalg.qr(torch.randn(5, 5, generator=torch.Generator().manual_seed(0)))
    q2, _ = torch.linalg.qr(torch.randn(4, 4, generator=torch.Generator().manual_seed(1)))
    s = torch.zeros(5, 4)
    s[:4, :4] = torch.diag(torch.tensor([2.0, 2.0, 2.0, 2.0]))
    assert effective_rank(q1 @ s @ q2) == pytest.approx(4.0)  # equal singular values: ER = rank
    assert entropy_effective_rank(q1 @ s @ q2) == pytest.approx(4.0)
    assert effective_rank(torch.zeros(3, 3)) == 0.0


def test_errors():
    with pytest.raises(ValueError, match="2-D"):
        effective_rank(torch.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        effective_rank(torch.tensor([[float("nan")]]))


def _mlp():
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(12, 16), nn.Tanh(), nn.Linear(16, 6)).double()


def _finite_difference(fn, v, h=1e-6):
    flat = v.reshape(-1)
    cols = []
    for i in range(flat.numel()):
        e = torch.zeros_like(flat)
        e[i] = h
        cols.append((fn((flat + e).reshape(v.shape)) - fn((flat - e).reshape(v.shape))).reshape(-1) / (2 * h))
    return torch.stack(cols, dim=1)


def test_jacobian_matches_finite_differences():
    net = _mlp()
    v = torch.randn(3, 4, dtype=torch.float64)

    def fn(u):
        return net(u.reshape(1, 12)).reshape(2, 3)

    j = action_feature_jacobian(fn, v)
    assert j.shape == (6, 12)
    with torch.no_grad():
        torch.testing.assert_close(j, _finite_difference(fn, v), rtol=1e-6, atol=1e-8)


def test_projected_jacobian_is_j_times_orthonormal_p():
    net = _mlp()
    v = torch.randn(12, dtype=torch.float64)
    full = action_feature_jacobian(net, v)
    jp = action_feature_jacobian(net, v, projection_dim=12, generator=torch.Generator().manual_seed(0))
    # P square orthonormal: singular values (and so ER) are preserved exactly.
    torch.testing.assert_close(torch.linalg.svdvals(jp), torch.linalg.svdvals(full))
    small = action_feature_jacobian(net, v, projection_dim=4, generator=torch.Generator().manual_seed(0))
    assert small.shape == (6, 4)
    summary = er_summary([full, full])
    assert summary["avg_err"] == pytest.approx(summary["avg_er"] / 6)
