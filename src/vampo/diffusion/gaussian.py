"""Closed-form reference for data x0 ~ N(m, s²I): the ideal denoiser and the exact sampler moments.

With D(x, σ) = m + s²/(s² + σ²)(x − m) every Euler and ancestral step is affine in (x − m):
    Euler:      x' − m = a·(x − m),            a = 1 + (σ' − σ)·σ/(s² + σ²)
    ancestral:  x' − m = a·(x − m) + σ_up·ε,   a = 1 + (σ_down − σ)·σ/(s² + σ²)
so from x_{σ_0} = σ_0·z the mean and variance after any schedule follow from a short recursion.
Used by the tests and by `vampo selfcheck`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from vampo.diffusion.samplers import append_dims


@dataclass(frozen=True)
class GaussianDenoiser:
    """The ideal denoiser E[x0 | x_σ] for x0 ~ N(m, s²I)."""

    m: float
    s: float

    def __call__(self, x: Tensor, sigma: Tensor, cond: object = None) -> Tensor:
        sig = append_dims(torch.as_tensor(sigma, dtype=x.dtype, device=x.device).expand(x.shape[0]), x.ndim)
        return self.m + self.s**2 / (self.s**2 + sig**2) * (x - self.m)


@dataclass(frozen=True)
class Moments:
    """Exact per-coordinate statistics of the final sample."""

    mean: float  # E[x_final]
    std: float  # Std[x_final]
    fork_std: float  # Std[x_final − x'_final] of two draws sharing x_{σ_0}


def exact_moments(sigmas: Tensor, m: float, s: float, stochastic_steps: int, eta: float = 1.0) -> Moments:
    """Mean/std of the hybrid sampler's output started from x_{σ_0} = σ_0·z, z ~ N(0, I)."""
    sig = [float(v) for v in sigmas.double()]
    offset, var = -m, sig[0] ** 2  # E[x − m] and Var[x] at σ_0
    fork_var = 0.0  # Var of the difference of two forks that share x_{σ_0}
    for i in range(len(sig) - 1):
        s0, s1 = sig[i], sig[i + 1]
        if i < stochastic_steps:
            up = min(s1, eta * math.sqrt(max(s1**2 * (s0**2 - s1**2) / s0**2, 0.0)))
            down = math.sqrt(max(s1**2 - up**2, 0.0))
        else:
            down, up = s1, 0.0
        a = 1 + (down - s0) * s0 / (s**2 + s0**2)
        offset, var = a * offset, a * a * var + up * up
        fork_var = a * a * fork_var + 2 * up * up
    return Moments(mean=m + offset, std=math.sqrt(var), fork_std=math.sqrt(fork_var))
