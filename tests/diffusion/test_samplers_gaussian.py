"""Samplers against the closed-form Gaussian: x0 ~ N(m, s²I), D(x, σ) = m + s²/(s²+σ²)(x − m).

Every step is affine in (x − m), so `exact_moments` gives the exact mean/std after any schedule; the
empirical moments of many samples must match it (1 %), which checks every step of every sampler.
"""

import math

import pytest
import torch

from vampo.diffusion import hybrid_sample, karras_sigmas
from vampo.diffusion.gaussian import GaussianDenoiser, exact_moments

M, S = 0.3, 0.5
N_STEPS = 18
SIGMAS = karras_sigmas(N_STEPS, 0.002, 80.0)
DEN = GaussianDenoiser(M, S)


def _draw(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return SIGMAS[0] * torch.randn(n, 4, generator=g)  # (N, 4): 4 iid coordinates per sample


@pytest.mark.parametrize("k", [0, 1, 5, N_STEPS], ids=["ode", "hybrid1", "hybrid5", "ancestral"])
def test_sample_moments_match_exact_recursion(k):
    x = _draw(250_000, seed=k)
    out = hybrid_sample(DEN, x, SIGMAS, stochastic_steps=k, generator=torch.Generator().manual_seed(100 + k))
    ref = exact_moments(SIGMAS, M, S, k)
    assert out.sample.shape == x.shape
    assert float(out.sample.mean()) == pytest.approx(ref.mean, rel=0.01)
    assert float(out.sample.std()) == pytest.approx(ref.std, rel=0.01)


@pytest.mark.parametrize("k", [1, 5, N_STEPS])
def test_fork_spread_matches_noise_carried_through_tail(k):
    """Two draws from the same x_T differ only through the stochastic steps' noise."""
    x = _draw(250_000, seed=7)
    a = hybrid_sample(DEN, x, SIGMAS, stochastic_steps=k, generator=torch.Generator().manual_seed(1)).sample
    b = hybrid_sample(DEN, x, SIGMAS, stochastic_steps=k, generator=torch.Generator().manual_seed(2)).sample
    ref = exact_moments(SIGMAS, M, S, k)
    assert float((a - b).std()) == pytest.approx(ref.fork_std, rel=0.01)


def test_k1_fork_is_first_noise_times_tail_gain_exactly():
    """k = 1: x_a − x_b = σ_up,0·(ε_a − ε_b)·Π_tail a_i, elementwise (the tail is affine and shared)."""
    x = _draw(64, seed=3).double()
    sig = SIGMAS.double()
    eps = torch.randn(2, 1, *x.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    a = hybrid_sample(DEN, x, sig, stochastic_steps=1, noise=eps[0]).sample
    b = hybrid_sample(DEN, x, sig, stochastic_steps=1, noise=eps[1]).sample
    s0, s1 = float(sig[0]), float(sig[1])
    sigma_up = math.sqrt(s1**2 * (s0**2 - s1**2) / s0**2)
    gain = 1.0
    for i in range(1, N_STEPS):
        si, sn = float(sig[i]), float(sig[i + 1])
        gain *= 1 + (sn - si) * si / (S**2 + si**2)
    torch.testing.assert_close(a - b, sigma_up * (eps[0, 0] - eps[1, 0]) * gain, rtol=1e-9, atol=1e-12)


def test_ode_std_converges_to_data_std_first_order():
    lows = {n: 1 - exact_moments(karras_sigmas(n, 0.002, 80.0), M, S, 0).std / S for n in (40, 400)}
    assert 0.06 < lows[40] < 0.08  # first-order Euler: ~7 % low at 40 steps
    assert 0 < lows[400] < 0.01  # < 1 % at 400 steps, ten times smaller
    assert lows[40] / lows[400] == pytest.approx(10, rel=0.05)
    x = _draw(100_000, seed=11)
    out = hybrid_sample(DEN, x, karras_sigmas(400, 0.002, 80.0), stochastic_steps=0)
    assert float(out.sample.std()) == pytest.approx(S * (1 - lows[400]), rel=0.01)


def test_ode_sampler_is_bit_deterministic():
    x = _draw(1000, seed=5)
    a = hybrid_sample(DEN, x, SIGMAS, stochastic_steps=0).sample
    b = hybrid_sample(DEN, x.clone(), SIGMAS, stochastic_steps=0).sample
    assert torch.equal(a, b)
