"""`hybrid_sample` bookkeeping: stored data, log-prob recompute, callbacks, input validation."""

import pytest
import torch
from torch import nn

from vampo.diffusion import StepInfo, gaussian_log_prob, hybrid_sample, karras_sigmas, step_log_prob
from vampo.diffusion.gaussian import GaussianDenoiser


class TinyDenoiser(nn.Module):
    """A small conv net with the denoiser signature (x, sigma (B,), cond) -> D."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.net = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.SiLU(), nn.Conv2d(8, 2, 3, padding=1))

    def forward(self, x, sigma, cond=None):
        c = torch.log(sigma).view(-1, 1, 1, 1).expand(-1, 1, *x.shape[2:])
        return x / (1 + sigma.view(-1, 1, 1, 1) ** 2) + self.net(torch.cat([x, c], dim=1))


SIGMAS = karras_sigmas(10, 0.002, 80.0)


def _x(b=3, seed=0):
    return SIGMAS[0] * torch.randn(b, 2, 6, 6, generator=torch.Generator().manual_seed(seed))


def test_outputs_have_documented_shapes_and_consistent_log_probs():
    den = TinyDenoiser()
    x = _x()
    out = hybrid_sample(den, x, SIGMAS, stochastic_steps=3, generator=torch.Generator().manual_seed(1))
    assert out.sample.shape == x.shape
    assert out.log_probs.shape == (3, 3) and out.log_probs.dtype == torch.float32
    assert out.xs.shape == out.samples.shape == out.means.shape == (3, *x.shape)
    assert out.stds.shape == (3,)
    assert torch.equal(out.xs[0], x)
    assert torch.equal(out.xs[1], out.samples[0])  # the chain is stored contiguously
    for i in range(3):
        torch.testing.assert_close(out.log_probs[:, i], gaussian_log_prob(out.samples[i], out.means[i], out.stds[i]))


@pytest.mark.parametrize("k", [1, 3])
def test_recomputed_step_gives_ratio_exactly_one(k):
    den = TinyDenoiser()
    with torch.no_grad():
        out = hybrid_sample(den, _x(), SIGMAS, stochastic_steps=k, generator=torch.Generator().manual_seed(2))
    for i in range(k):
        new = step_log_prob(den, out.xs[i], SIGMAS[i], SIGMAS[i + 1], out.samples[i])
        ratio = torch.exp(new - out.log_probs[:, i])
        assert torch.equal(ratio, torch.ones_like(ratio))  # == 1.0 in float32, not merely close


def test_recompute_has_gradient_through_the_mean():
    den = TinyDenoiser()
    with torch.no_grad():
        out = hybrid_sample(den, _x(), SIGMAS, stochastic_steps=1, generator=torch.Generator().manual_seed(3))
    lp = step_log_prob(den, out.xs[0], SIGMAS[0], SIGMAS[1], out.samples[0])
    lp.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in den.parameters())


def test_explicit_noise_reproduces_generator_noise():
    den = GaussianDenoiser(0.0, 1.0)
    x = _x()
    g = torch.Generator().manual_seed(5)
    a = hybrid_sample(den, x, SIGMAS, stochastic_steps=2, generator=g)
    g = torch.Generator().manual_seed(5)
    noise = torch.stack([torch.randn(x.shape, generator=g) for _ in range(2)])
    b = hybrid_sample(den, x, SIGMAS, stochastic_steps=2, noise=noise)
    assert torch.equal(a.sample, b.sample) and torch.equal(a.log_probs, b.log_probs)


def test_fully_ancestral_last_step_is_a_dirac():
    out = hybrid_sample(GaussianDenoiser(0.0, 1.0), _x(), SIGMAS, stochastic_steps=len(SIGMAS) - 1)
    assert out.log_probs.shape == (3, 10)
    assert float(out.stds[-1]) == 0.0 and torch.equal(out.log_probs[:, -1], torch.zeros(3))
    assert bool((out.stds[:-1] > 0).all())


def test_callback_sees_every_step_and_first_denoised_is_kept():
    den = TinyDenoiser()
    seen: list[StepInfo] = []
    x = _x()
    out = hybrid_sample(den, x, SIGMAS, stochastic_steps=1, callback=seen.append)
    assert [s.i for s in seen] == list(range(10))
    assert [s.stochastic for s in seen] == [True] + [False] * 9
    assert [float(s.sigma) for s in seen] == SIGMAS[:-1].tolist()
    with torch.no_grad():
        torch.testing.assert_close(out.first_denoised, den(x, SIGMAS[0].expand(3), None))
    out0 = hybrid_sample(den, x, SIGMAS, stochastic_steps=0)
    torch.testing.assert_close(out0.first_denoised, out.first_denoised)
    assert out0.log_probs.shape == (3, 0)


def test_denoiser_receives_batch_sigma_and_cond():
    calls = []

    def den(x, sigma, cond):
        calls.append((sigma.shape, cond))
        return torch.zeros_like(x)

    hybrid_sample(den, _x(), SIGMAS, cond={"text": 1}, stochastic_steps=1)
    assert all(shape == (3,) and cond == {"text": 1} for shape, cond in calls)


@pytest.mark.parametrize("k", [-1, 11, 1.5, True])
def test_stochastic_steps_out_of_range(k):
    with pytest.raises(ValueError, match=r"stochastic_steps must be an integer in \[0, 10\]"):
        hybrid_sample(GaussianDenoiser(0, 1), _x(), SIGMAS, stochastic_steps=k)


def test_bad_schedules_and_shapes_are_reported():
    den = GaussianDenoiser(0, 1)
    with pytest.raises(ValueError, match="strictly decreasing"):
        hybrid_sample(den, _x(), torch.tensor([1.0, 2.0, 0.0]))
    with pytest.raises(ValueError, match="must end with 0"):
        hybrid_sample(den, _x(), torch.tensor([2.0, 1.0]))
    with pytest.raises(ValueError, match=r"noise must have shape \(2, 3, 2, 6, 6\)"):
        hybrid_sample(den, _x(), SIGMAS, stochastic_steps=2, noise=torch.zeros(1, 3, 2, 6, 6))
    with pytest.raises(ValueError, match=r"denoiser returned \(3, 2\), expected a tensor of shape \(3, 2, 6, 6\)"):
        hybrid_sample(lambda x, s, c: torch.zeros(3, 2), _x(), SIGMAS)
