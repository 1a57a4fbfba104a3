"""Noise-level schedules (EDM notation): tensors of σ, strictly decreasing, ending in 0."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def karras_sigmas(
    num_steps: int,
    sigma_min: float,
    sigma_max: float,
    rho: float = 7.0,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Karras et al. (2022) eq. 5: σ_i = (σ_max^(1/ρ) + i/(n−1)(σ_min^(1/ρ) − σ_max^(1/ρ)))^ρ, then 0.

    Returns shape (num_steps + 1,). With num_steps == 1 the schedule is [σ_max, 0].
    """
    if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive integer, got {num_steps!r}")
    if not (math.isfinite(sigma_min) and math.isfinite(sigma_max) and 0 < sigma_min < sigma_max):
        raise ValueError(f"need 0 < sigma_min < sigma_max, got sigma_min={sigma_min}, sigma_max={sigma_max}")
    if not rho > 0:
        raise ValueError(f"rho must be positive, got {rho}")
    # float64 for the ramp so that float32 schedules are strictly decreasing even for long ones.
    ramp = (
        torch.linspace(0, 1, num_steps, dtype=torch.float64) if num_steps > 1 else torch.zeros(1, dtype=torch.float64)
    )
    min_inv_rho, max_inv_rho = sigma_min ** (1 / rho), sigma_max ** (1 / rho)
    sigmas = (max_inv_rho + ramp * (min_inv_rho - max_inv_rho)) ** rho
    sigmas = torch.cat([sigmas, sigmas.new_zeros(1)]).to(dtype)
    if not bool((sigmas[1:] < sigmas[:-1]).all()):
        raise ValueError(
            f"{num_steps} steps between sigma_min={sigma_min} and sigma_max={sigma_max} are not strictly "
            f"decreasing in {dtype}; use fewer steps or a wider range"
        )
    return sigmas.to(device) if device is not None else sigmas


def check_sigmas(sigmas: Tensor) -> None:
    """Validate a sampling schedule: 1-D, ≥ 2 entries, finite, σ_0 > 0, strictly decreasing, last = 0."""
    if not isinstance(sigmas, Tensor):
        raise TypeError(f"sigmas must be a torch.Tensor, got {type(sigmas).__name__}")
    if sigmas.ndim != 1 or sigmas.numel() < 2:
        raise ValueError(f"sigmas must be 1-D with at least 2 entries (…, 0), got shape {tuple(sigmas.shape)}")
    if not bool(torch.isfinite(sigmas).all()):
        raise ValueError(f"sigmas contains non-finite values: {sigmas.tolist()}")
    if float(sigmas[-1]) != 0.0:
        raise ValueError(f"sigmas must end with 0 (the clean sample), last entry is {float(sigmas[-1])}")
    diffs = sigmas[1:] - sigmas[:-1]
    bad = torch.nonzero(diffs >= 0).flatten()
    if bad.numel():
        i = int(bad[0])
        raise ValueError(
            f"sigmas must be strictly decreasing; sigmas[{i}]={float(sigmas[i])} <= sigmas[{i + 1}]="
            f"{float(sigmas[i + 1])}"
        )


def exponential_sigmas(
    num_steps: int,
    sigma_min: float,
    sigma_max: float,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """σ_i = exp(ln σ_max + i/(n−1)·(ln σ_min − ln σ_max)), then 0: (n+1,) (VPP's get_sigmas_exponential)."""
    # num_steps == 1 gives [σ_max, 0], as VPP's torch.linspace does.
    if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive integer, got {num_steps!r}")
    if not (math.isfinite(sigma_min) and math.isfinite(sigma_max) and 0 < sigma_min < sigma_max):
        raise ValueError(f"need 0 < sigma_min < sigma_max, got sigma_min={sigma_min}, sigma_max={sigma_max}")
    # float64 then one rounding to `dtype`: VPP computes in float32, which differs by a few ulp at most.
    log_sigmas = torch.linspace(math.log(sigma_max), math.log(sigma_min), num_steps, dtype=torch.float64)
    sigmas = torch.cat([log_sigmas.exp(), log_sigmas.new_zeros(1)]).to(dtype)
    if not bool((sigmas[1:] < sigmas[:-1]).all()):
        raise ValueError(
            f"{num_steps} steps between sigma_min={sigma_min} and sigma_max={sigma_max} are not strictly "
            f"decreasing in {dtype}; use fewer steps or a wider range"
        )
    return sigmas.to(device) if device is not None else sigmas
