"""EDM preconditioning (Karras et al. 2022, Table 1) as a thin wrapper around a raw network.

    D_θ(x; σ) = c_skip(σ)·x + c_out(σ)·F_θ(c_in(σ)·x; c_noise(σ))

for three parameterisations of F: x0 (F predicts the clean sample), eps (F predicts the noise) and
v (F predicts v; Stable Video Diffusion with σ_data = 1). Also the EDM training-σ distribution
(log-normal; VPP's truncated log-logistic for its action head) and loss weight λ(σ) = (σ² + σ_data²)/(σ·σ_data)².
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor, nn

from vampo.diffusion.samplers import append_dims

Prediction = Literal["x0", "eps", "v", "edm"]


@dataclass(frozen=True)
class Preconditioning:
    """Which quantity the raw network predicts, and the data scale it assumes."""

    # "edm": EDM's own F-prediction (c_out = σ·σ_d/√(σ²+σ_d²)); "v": SVD's v-prediction (c_out negated);
    # "eps": noise prediction (c_skip = 1, c_out = −σ); "x0": direct clean-sample prediction.
    prediction: Prediction = "edm"
    # Std of the data; EDM's default 0.5 for images, 1.0 for SVD's latents (VPP's UNet).
    sigma_data: float = 0.5
    # Mean/std of ln σ at training time (EDM Table 1: −1.2 / 1.2; SVD fine-tuning: 0.7 / 1.6).
    p_mean: float = -1.2
    p_std: float = 1.2

    def __post_init__(self) -> None:
        if self.prediction not in ("x0", "eps", "v", "edm"):
            raise ValueError(f"prediction must be one of x0, eps, v, edm; got {self.prediction!r}")
        if not self.sigma_data > 0:
            raise ValueError(f"sigma_data must be positive, got {self.sigma_data}")


# The conventions the project uses; SVD's is what VPP's UNet was trained with (docs/design.md §4).
EDM_DEFAULT = Preconditioning(prediction="edm", sigma_data=0.5, p_mean=-1.2, p_std=1.2)
SVD_VPRED = Preconditioning(prediction="v", sigma_data=1.0, p_mean=0.7, p_std=1.6)


def scalings(sigma: Tensor, pre: Preconditioning) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(c_skip, c_out, c_in, c_noise) of EDM Table 1 for the given parameterisation; c_noise = ¼ ln σ."""
    sigma = torch.as_tensor(sigma, dtype=torch.float32)
    sd = pre.sigma_data
    c_in = 1 / (sigma**2 + sd**2).sqrt()
    c_noise = 0.25 * sigma.log()
    if pre.prediction == "edm":
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = sigma * sd / (sigma**2 + sd**2).sqrt()
    elif pre.prediction == "v":
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = -sigma * sd / (sigma**2 + sd**2).sqrt()
    elif pre.prediction == "eps":
        c_skip = torch.ones_like(sigma)
        c_out = -sigma
    else:  # x0
        c_skip = torch.zeros_like(sigma)
        c_out = torch.ones_like(sigma)
    return c_skip, c_out, c_in, c_noise


RawNet = Callable[[Tensor, Tensor, Any], Tensor]


class EDMDenoiser(nn.Module):
    """D_θ(x, σ, cond) = c_skip·x + c_out·F_θ(c_in·x, c_noise, cond); σ is a (B,) tensor.

    `net(x_in, c_noise, cond)` is the raw network; c_noise has shape (B,). The network runs in
    whatever dtype autocast picks; the skip connection is combined in x's dtype.
    """

    def __init__(self, net: nn.Module | RawNet, pre: Preconditioning = EDM_DEFAULT):
        super().__init__()
        self.net = net
        self.pre = pre

    def forward(self, x: Tensor, sigma: Tensor | float, cond: Any = None) -> Tensor:
        sigma = torch.as_tensor(sigma, device=x.device, dtype=torch.float32)
        if sigma.ndim == 0:
            sigma = sigma.expand(x.shape[0])
        if sigma.shape != (x.shape[0],):
            raise ValueError(f"sigma must be (B,) = ({x.shape[0]},), got {tuple(sigma.shape)}")
        c_skip, c_out, c_in, c_noise = (append_dims(c, x.ndim) for c in scalings(sigma, self.pre))
        F = self.net((c_in * x).to(x.dtype), c_noise.flatten(), cond)
        if F.shape != x.shape:
            raise ValueError(f"raw network returned shape {tuple(F.shape)}, expected {tuple(x.shape)}")
        return (c_skip * x + c_out * F.to(torch.float32)).to(x.dtype)


def sample_training_sigmas(
    n: int, pre: Preconditioning, generator: torch.Generator | None = None, device: torch.device | str | None = None
) -> Tensor:
    """ln σ ~ N(P_mean, P_std²) (EDM eq. of Table 1, "training"); shape (n,)."""
    z = torch.randn(n, generator=generator, device=device)
    return (pre.p_mean + pre.p_std * z).exp()


def sample_log_logistic_sigmas(
    n: int,
    loc: float,
    scale: float,
    sigma_min: float,
    sigma_max: float,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """σ = exp(loc + s·logit(u)), u ~ U[F(σ_min), F(σ_max)), F(σ) = sigmoid((ln σ − loc)/s): VPP's rand_log_logistic."""
    # The log-logistic density truncated to [σ_min, σ_max] by inverse-CDF sampling; float64 inside, float32 out,
    # as VPP does. VPP trains its action head with loc = ln σ_data, scale 0.5, σ ∈ [0.001, 80].
    if not isinstance(n, int) or isinstance(n, bool) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    if not (math.isfinite(loc) and math.isfinite(scale) and scale > 0):
        raise ValueError(f"need a finite loc and a finite scale > 0, got loc={loc}, scale={scale}")
    if not (math.isfinite(sigma_min) and math.isfinite(sigma_max) and 0 < sigma_min < sigma_max):
        raise ValueError(f"need 0 < sigma_min < sigma_max, got sigma_min={sigma_min}, sigma_max={sigma_max}")

    def cdf(sigma: float) -> float:
        return 1.0 / (1.0 + math.exp(-(math.log(sigma) - loc) / scale))

    lo, hi = cdf(sigma_min), cdf(sigma_max)
    u = torch.rand(n, generator=generator, device=device, dtype=torch.float64) * (hi - lo) + lo
    return (u.logit() * scale + loc).exp().to(torch.float32)


def loss_weight(sigma: Tensor, pre: Preconditioning) -> Tensor:
    """λ(σ) = (σ² + σ_d²)/(σ·σ_d)², which makes the effective network target unit-variance."""
    sd = pre.sigma_data
    return (sigma**2 + sd**2) / (sigma * sd) ** 2


def denoising_loss(
    denoiser: Callable[[Tensor, Tensor, Any], Tensor],
    x0: Tensor,
    cond: Any,
    pre: Preconditioning,
    generator: torch.Generator | None = None,
    sigma: Tensor | None = None,
) -> Tensor:
    """L = E_σ,ε λ(σ)·||D(x0 + σε, σ, c) − x0||² (mean over elements, then batch) — the EDM/SFT loss."""
    b = x0.shape[0]
    if sigma is None:
        sigma = sample_training_sigmas(b, pre, generator, device=x0.device)
    eps = torch.randn(x0.shape, generator=generator, device=x0.device, dtype=x0.dtype)
    x_noisy = x0 + append_dims(sigma, x0.ndim).to(x0.dtype) * eps
    denoised = denoiser(x_noisy, sigma, cond)
    err = ((denoised.float() - x0.float()) ** 2).mean(dim=tuple(range(1, x0.ndim)))
    return (loss_weight(sigma, pre) * err).mean()
