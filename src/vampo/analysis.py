"""Vision–action coupling: effective rank of the Jacobian J = ∂a/∂v (paper §4, "effective rank").

Two quantities, each named for what it is:
- `effective_rank` — the paper's form, ER(J) = (Σ σ_i)² / Σ σ_i² (what its tables report);
- `entropy_effective_rank` — Roy & Vetterli (2007), exp(−Σ p_i ln p_i) with p_i = σ_i / Σ σ_j, which the paper
  cites but does not compute.
Both lie in [1, rank(J)]; ERR = mean ER / ER_max with ER_max = min(d_a, d_v).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor


def singular_values(matrix: Tensor | np.ndarray) -> Tensor:
    """Singular values of a 2-D matrix, float64, descending."""
    m = torch.as_tensor(matrix).detach().to(torch.float64)
    if m.ndim != 2:
        raise ValueError(f"expected a 2-D matrix, got shape {tuple(m.shape)}")
    if not bool(torch.isfinite(m).all()):
        raise ValueError("matrix contains non-finite values")
    return torch.linalg.svdvals(m)


def effective_rank(matrix: Tensor | np.ndarray) -> float:
    """Paper's ER(J) = (Σσ_i)² / Σσ_i²; 0 for the zero matrix."""
    s = singular_values(matrix)
    denom = float((s**2).sum())
    return float(s.sum() ** 2 / denom) if denom > 0 else 0.0


def entropy_effective_rank(matrix: Tensor | np.ndarray) -> float:
    """Roy & Vetterli's effective rank exp(−Σ p_i ln p_i), p_i = σ_i/Σσ_j; 0 for the zero matrix."""
    s = singular_values(matrix)
    total = float(s.sum())
    if total <= 0:
        return 0.0
    p = s[s > 0] / total
    return float(torch.exp(-(p * p.log()).sum()))


def cumulative_spectrum(matrix: Tensor | np.ndarray) -> np.ndarray:
    """Normalised cumulative singular-value curve c_k = Σ_{i≤k} σ_i / Σ σ_i (the paper's SVD plot)."""
    s = singular_values(matrix).numpy()
    return np.cumsum(s) / max(float(s.sum()), 1e-300)


def action_feature_jacobian(
    fn: Callable[[Tensor], Tensor],
    v: Tensor,
    projection_dim: int | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """J = ∂ flat(fn(v)) / ∂ flat(v) at one point v, shape (d_a, d_v) — or (d_a, p) for J·P.

    With `projection_dim` = p, v is restricted to v + P z for an orthonormal random P (d_v × p) and the
    p Jacobian-vector products J·P are taken instead (for large v); P is drawn from `generator`.
    `fn` must be deterministic (fix the AGM's sampling noise inside it).
    """
    v = v.detach()
    shape = v.shape
    flat = v.reshape(-1)  # (d_v,)

    def f_flat(u: Tensor) -> Tensor:
        return fn(u.reshape(shape)).reshape(-1)  # (d_a,)

    # torch.autograd.functional.jacobian (one backward per output) works for any differentiable fn,
    # including attention kernels without forward-mode support.
    if projection_dim is None:
        return torch.autograd.functional.jacobian(f_flat, flat)  # (d_a, d_v)
    d_v = flat.numel()
    if not 0 < projection_dim <= d_v:
        raise ValueError(f"projection_dim must be in [1, {d_v}], got {projection_dim}")
    gauss = torch.randn(d_v, projection_dim, generator=generator, dtype=torch.float64).to(flat.dtype)
    P, _ = torch.linalg.qr(gauss)  # (d_v, p), orthonormal columns: singular values of J·P ≤ those of J
    P = P.to(flat.device)

    def f_proj(z: Tensor) -> Tensor:
        return f_flat(flat + P @ z)

    z0 = torch.zeros(projection_dim, dtype=flat.dtype, device=flat.device)
    return torch.autograd.functional.jacobian(f_proj, z0)  # (d_a, p)


def er_summary(jacobians: list[Tensor]) -> dict[str, float]:
    """Avg ER, Avg ERR (ER_max = min(d_a, d_v)) and the entropy form, over evaluation states."""
    if not jacobians:
        raise ValueError("no Jacobians given")
    ers = [effective_rank(j) for j in jacobians]
    er_max = min(jacobians[0].shape)
    return {
        "avg_er": float(np.mean(ers)),
        "avg_err": float(np.mean(ers) / er_max),
        "avg_entropy_er": float(np.mean([entropy_effective_rank(j) for j in jacobians])),
        "er_max": float(er_max),
        "num_states": len(jacobians),
    }
