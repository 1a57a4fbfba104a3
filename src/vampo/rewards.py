"""Verifiable rewards for GRPO post-training: latent consistency (paper §3.3), per frame, pixel, and a registry.

    r = −λ_L1 · mean|x̂0 − x0| + λ_cos · cos(flat x̂0, flat x0)          (paper eq. "latent-consistency reward")

Every reward maps `(pred, target, **kwargs)` with tensors of shape (N, F, C, h, w) (any N ≥ 1, so partial
batches work) to a float32 tensor of shape (N,) or, for the per-frame variants, (N, F). Users add their own
with `@register_reward("name")`; the trainer looks rewards up by name in `REWARDS`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

RewardFn = Callable[..., Tensor]

# name → reward function; filled by `register_reward` (no classes built from strings).
REWARDS: dict[str, RewardFn] = {}


def register_reward(name: str) -> Callable[[RewardFn], RewardFn]:
    """Decorator: add the function to `REWARDS` under `name` (re-registering a name replaces the entry)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"reward name must be a non-empty string, got {name!r}")

    def deco(fn: RewardFn) -> RewardFn:
        REWARDS[name] = fn
        return fn

    return deco


def get_reward(name: str) -> RewardFn:
    """The registered reward called `name`; the error lists the known names."""
    if name not in REWARDS:
        raise ValueError(f"unknown reward {name!r}; registered rewards: {sorted(REWARDS)}")
    return REWARDS[name]


def _check_pair(pred: Tensor, target: Tensor, min_ndim: int = 1) -> None:
    if pred.shape != target.shape:
        raise ValueError(f"pred has shape {tuple(pred.shape)} but target has shape {tuple(target.shape)}")
    if pred.ndim < min_ndim:
        raise ValueError(f"reward inputs need at least {min_ndim} dims (N, ...), got shape {tuple(pred.shape)}")


def _consistency(pred: Tensor, target: Tensor, l1_weight: float, cos_weight: float, start_dim: int) -> Tensor:
    """−λ_L1·mean|x̂0 − x0| + λ_cos·cos over the dims from `start_dim` on, in float32."""
    p = pred.float().flatten(start_dim)
    t = target.float().flatten(start_dim)
    l1 = (p - t).abs().mean(dim=-1)
    cos = F.cosine_similarity(p, t, dim=-1, eps=1e-8)
    return -l1_weight * l1 + cos_weight * cos


@register_reward("latent")
def latent_consistency(pred: Tensor, target: Tensor, l1_weight: float = 1.0, cos_weight: float = 1.0) -> Tensor:
    """Paper's latent-consistency reward per sample: (N, ...) × (N, ...) → (N,)."""
    _check_pair(pred, target, 1)
    if pred.ndim == 1:  # (N,) of scalars: each sample is one number
        return _consistency(pred[:, None], target[:, None], l1_weight, cos_weight, 1)
    return _consistency(pred, target, l1_weight, cos_weight, 1)


@register_reward("latent_per_frame")
def latent_consistency_per_frame(
    pred: Tensor, target: Tensor, l1_weight: float = 1.0, cos_weight: float = 1.0
) -> Tensor:
    """The same reward per frame (the reference code's form): (N, F, ...) × (N, F, ...) → (N, F)."""
    _check_pair(pred, target, 3)
    return _consistency(pred, target, l1_weight, cos_weight, 2)


@register_reward("pixel")
def pixel_consistency(
    pred: Tensor,
    target: Tensor,
    decode: Callable[[Tensor], Tensor] | None = None,
    l1_weight: float = 1.0,
    cos_weight: float = 1.0,
    chunk: int = 16,
) -> Tensor:
    """Pixel-level variant (paper ablation): decode both latent clips with the VAE, then the same L1 + cos → (N,).

    `decode` maps latents (M, C, h, w) to frames (M, 3, H, W); frames of a clip are decoded `chunk` at a time.
    """
    _check_pair(pred, target, 3)
    if decode is None:
        raise ValueError("the pixel reward needs a VAE `decode` callable (latents (M, C, h, w) → frames (M, 3, H, W))")
    n, f = pred.shape[:2]

    def frames(z: Tensor) -> Tensor:
        flat = z.flatten(0, 1)  # (N·F, C, h, w)
        with torch.no_grad():
            out = torch.cat([decode(flat[i : i + chunk]) for i in range(0, flat.shape[0], chunk)])
        return out.reshape(n, f, *out.shape[1:])  # (N, F, 3, H, W)

    return _consistency(frames(pred), frames(target), l1_weight, cos_weight, 1)
