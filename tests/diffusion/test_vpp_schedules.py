"""VPP's σ schedule (exponential), its training-σ density (truncated log-logistic) and its DDIM sampler."""

from __future__ import annotations

import math

import pytest
import torch

from vampo.diffusion import check_sigmas, euler_sample, euler_step, exponential_sigmas, sample_log_logistic_sigmas

# VPP's CALVIN settings: σ ∈ [0.001, 80], 10 sampling steps, loc = ln σ_data = ln 0.5, scale 0.5.
SMIN, SMAX, LOC, SCALE = 0.001, 80.0, math.log(0.5), 0.5


def test_exponential_matches_closed_form_and_vpp():
    n = 10
    sig = exponential_sigmas(n, SMIN, SMAX)
    assert sig.shape == (n + 1,) and sig.dtype == torch.float32
    for i in range(n):
        expect = math.exp(math.log(SMAX) + i / (n - 1) * (math.log(SMIN) - math.log(SMAX)))
        assert math.isclose(float(sig[i]), expect, rel_tol=1e-6)
    assert float(sig[0]) == pytest.approx(SMAX) and float(sig[n - 1]) == pytest.approx(SMIN, rel=1e-6)
    assert float(sig[-1]) == 0.0
    check_sigmas(sig)
    # VPP's own float32 construction: linspace of the logs, exp, then a zero.
    vpp = torch.cat([torch.linspace(math.log(SMAX), math.log(SMIN), n).exp(), torch.zeros(1)])
    assert torch.allclose(sig, vpp, rtol=1e-6, atol=0)
    # Log-linear: equal ratios between consecutive non-zero σ.
    ratios = sig[1:n] / sig[: n - 1]
    assert torch.allclose(ratios, ratios[0].expand_as(ratios), rtol=1e-5)


def test_exponential_single_step_dtype_device_and_long():
    assert exponential_sigmas(1, SMIN, SMAX).tolist() == pytest.approx([SMAX, 0.0])
    assert exponential_sigmas(4, SMIN, SMAX, dtype=torch.float64).dtype == torch.float64
    assert exponential_sigmas(4, SMIN, SMAX, device="cpu").device.type == "cpu"
    check_sigmas(exponential_sigmas(1000, SMIN, SMAX))


@pytest.mark.parametrize(
    "args, match",
    [
        ((0, SMIN, SMAX), "num_steps"),
        ((2.0, SMIN, SMAX), "num_steps"),
        ((5, SMAX, SMIN), "sigma_min < sigma_max"),
        ((5, 0.0, SMAX), "sigma_min < sigma_max"),
        ((5, SMIN, float("inf")), "sigma_min < sigma_max"),
    ],
)
def test_exponential_rejects_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        exponential_sigmas(*args)


def truncated_log_logistic_cdf(sigma: torch.Tensor) -> torch.Tensor:
    """P(σ' ≤ σ) of the log-logistic (loc, scale) restricted to [σ_min, σ_max]."""

    def f(s):
        return torch.sigmoid((torch.as_tensor(s, dtype=torch.float64).log() - LOC) / SCALE)

    return (f(sigma) - f(SMIN)) / (f(SMAX) - f(SMIN))


def test_log_logistic_samples_follow_the_truncated_density():
    n = 20000
    s = sample_log_logistic_sigmas(n, LOC, SCALE, SMIN, SMAX, generator=torch.Generator().manual_seed(0))
    assert s.shape == (n,) and s.dtype == torch.float32
    assert bool((s >= torch.tensor(SMIN)).all() and (s <= torch.tensor(SMAX)).all())
    # Kolmogorov–Smirnov distance to the exact CDF; the 1 % critical value at n = 20000 is 1.63/√n ≈ 0.0115.
    x = s.double().sort().values
    cdf = truncated_log_logistic_cdf(x)
    i = torch.arange(1, n + 1, dtype=torch.float64)
    ks = float(torch.maximum(i / n - cdf, cdf - (i - 1) / n).max())
    assert ks < 1.63 / math.sqrt(n), ks
    # The median of the log-logistic is exp(loc) = σ_data (the truncation is nearly symmetric in ln σ here).
    assert float(s.median()) == pytest.approx(0.5, rel=0.03)


def test_log_logistic_is_deterministic_in_its_generator():
    def draw(seed):
        return sample_log_logistic_sigmas(64, LOC, SCALE, SMIN, SMAX, generator=torch.Generator().manual_seed(seed))

    assert torch.equal(draw(3), draw(3)) and not torch.equal(draw(3), draw(4))
    assert sample_log_logistic_sigmas(0, LOC, SCALE, SMIN, SMAX).shape == (0,)
    # Same uniform draws as VPP's rand_log_logistic (float64 inverse CDF, then float32).
    g = torch.Generator().manual_seed(3)
    lo, hi = (torch.tensor(v, dtype=torch.float64).log().sub(LOC).div(SCALE).sigmoid() for v in (SMIN, SMAX))
    u = torch.rand(64, generator=g, dtype=torch.float64) * (hi - lo) + lo
    assert torch.equal(draw(3), u.logit().mul(SCALE).add(LOC).exp().float())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n": -1}, "n must"),
        ({"scale": 0.0}, "scale"),
        ({"sigma_min": 1.0, "sigma_max": 0.5}, "sigma_min < sigma_max"),
    ],
)
def test_log_logistic_rejects_bad_arguments(kwargs, match):
    args = {"n": 4, "loc": LOC, "scale": SCALE, "sigma_min": SMIN, "sigma_max": SMAX, **kwargs}
    with pytest.raises(ValueError, match=match):
        sample_log_logistic_sigmas(**args)


def _toy_denoiser(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """A smooth, non-linear stand-in for D(x; σ)."""
    return x / (1 + sigma**2) + 0.1 * torch.sin(3 * x) * sigma / (1 + sigma)


def vpp_ddim_step(x: torch.Tensor, denoised: torch.Tensor, sigma, sigma_next) -> torch.Tensor:
    """VPP's sample_ddim update: t = −ln σ, h = t' − t, x' = (e^{−t'}/e^{−t})·x − expm1(−h)·D."""
    t, t_next = sigma.log().neg(), sigma_next.log().neg()
    h = t_next - t
    return (t_next.neg().exp() / t.neg().exp()) * x - (-h).expm1() * denoised


def test_ddim_on_the_exponential_schedule_is_euler_step_by_step():
    sigmas = exponential_sigmas(10, SMIN, SMAX)
    x0 = SMAX * torch.randn(3, 10, 7, generator=torch.Generator().manual_seed(0))
    x_vpp, x_ours = x0.clone(), x0.clone()
    for i in range(len(sigmas) - 1):
        s, s_next = sigmas[i], sigmas[i + 1]
        d_vpp, d_ours = _toy_denoiser(x_vpp, s), _toy_denoiser(x_ours, s)
        x_vpp, x_ours = vpp_ddim_step(x_vpp, d_vpp, s, s_next), euler_step(x_ours, d_ours, s, s_next)
        scale = float(x_vpp.abs().max())
        assert float((x_vpp - x_ours).abs().max()) <= 1e-5 * scale, i
    # The last step goes to σ = 0 (t' = ∞, expm1(−∞) = −1) and lands on the denoiser output itself.
    assert torch.equal(vpp_ddim_step(x0, d_vpp, sigmas[-2], sigmas[-1]), d_vpp)
    whole = euler_sample(lambda x, s, c: _toy_denoiser(x, s[:, None, None]), x0, sigmas)  # s: (B,)
    assert torch.allclose(whole, x_vpp, rtol=1e-5, atol=1e-6)
