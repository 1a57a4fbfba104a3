"""Vision–action coupling of a video action policy: ER of J = ∂a/∂v at evaluation states (paper Table 2).

v is what the AGM sees of the VPM: the first-step feature tokens (B, F, N, C) that enter the Video Former (after
the policy's `feature_pool`: N = 512 for the `tiny` preset, 32 for `tiny_pooled`'s 4 × 4 maps);
a is the sampled action chunk (K × 7) with the AGM's initial noise fixed, so a(v) is a deterministic
function and J its Jacobian. v is large (F·N·C), so J is taken along p random orthonormal directions
(J·P, p × d_a), and ER_max = min(d_a, p).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from vampo.analysis import action_feature_jacobian, cumulative_spectrum, er_summary


def policy_jacobians(
    policy: Any,
    first_latents: list[Tensor],
    text_tokens: Tensor,
    goal: Tensor,
    projection_dim: int | None = 64,
    seed: int = 0,
    progress: Callable[[Iterable[int]], Iterable[int]] | None = None,
    proprio: Tensor | None = None,
) -> list[Tensor]:
    """One Jacobian per state b of the batch: (K·7, p) (or (K·7, d_v) without projection).

    `progress` wraps the loop over states (e.g. a tqdm bar); it does not change the result. `proprio` (B, 15) is
    the robot state for AGMs that read it (held fixed: J is taken with respect to the visual features only).
    """
    b = first_latents[0].shape[0]
    device = first_latents[0].device  # the policy's: its noise is drawn there

    def gen(s: int) -> torch.Generator:
        return torch.Generator(device=device).manual_seed(s)

    out = []
    for i in progress(range(b)) if progress is not None else range(b):
        feats = policy.features([z[i : i + 1] for z in first_latents], text_tokens[i : i + 1],
                                gen(seed + i)).float()  # (1, F, N, C)  # fmt: skip

        def fn(v: Tensor, i: int = i) -> Tensor:
            cond = policy.agm_cond(v, goal[i : i + 1], None if proprio is None else proprio[i : i + 1])
            g = gen(10_000 + seed + i)  # the same AGM noise on every call
            return policy.agm.sample(cond, g, differentiable=True)  # (1, K, 7)

        # The random projection is drawn on the CPU (the analysis moves it to the features' device).
        out.append(action_feature_jacobian(fn, feats, projection_dim, torch.Generator().manual_seed(seed)))
    return out


def coupling_report(jacobians: list[Tensor]) -> dict[str, Any]:
    """Avg ER / ERR / entropy ER and the mean normalised cumulative singular-value curve."""
    curve = np.mean([cumulative_spectrum(j) for j in jacobians], axis=0)
    return {**er_summary(jacobians), "cumulative_spectrum": curve.tolist()}
