"""GRPO rollout with the Euler Hybrid sampler and the group-shared first step (docs/design.md §2).

For B conditions and group size G (N = B·G samples, group-major):

1. one x_{σ_0} = σ_0·z per condition, shared by its group (paper Algorithm 1, line 4);
2. the first (ancestral) step's denoiser runs ONCE per condition (B forwards): all G members have the same
   Gaussian mean μ_θ(x_{σ_0}, σ_0, c), so the mean is expanded to G members and G different ε are added;
3. stochastic steps 2..k (the "5-step SDE" ablation, or k = all for DDPO-style) run per sample, since the
   members have diverged;
4. the deterministic Euler tail runs batched over all N under `torch.inference_mode()`.

`share_first_step=False` is the reference way (N forwards at every step); with the same generator it draws the
same noise in the same order, so both paths give the same samples up to float rounding.
Everything the update needs is stored per step: x, σ, σ', the sampled x', the old log-prob (no scheduler state).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from vampo.diffusion import StepInfo, ancestral_step, check_sigmas, euler_sample, gaussian_log_prob

Denoiser = Callable[[Tensor, Tensor, Any], Tensor]


def expand_cond(cond: Any, group_size: int) -> Any:
    """Repeat every tensor of a cond dict G times along dim 0 (group-major, docs/interfaces.md)."""
    if cond is None or group_size == 1:
        return cond
    if isinstance(cond, Tensor):
        return cond.repeat_interleave(group_size, dim=0)
    if isinstance(cond, Mapping):
        return {k: expand_cond(v, group_size) for k, v in cond.items()}
    raise TypeError(f"cond must be None, a tensor or a dict of tensors, got {type(cond).__name__}")


def slice_cond(cond: Any, index: slice | Tensor) -> Any:
    """cond restricted to the rows `index` of its batch dim."""
    if cond is None:
        return None
    if isinstance(cond, Tensor):
        return cond[index]
    if isinstance(cond, Mapping):
        return {k: slice_cond(v, index) for k, v in cond.items()}
    raise TypeError(f"cond must be None, a tensor or a dict of tensors, got {type(cond).__name__}")


def chunked(denoiser: Denoiser, chunk: int | None) -> Denoiser:
    """The same denoiser evaluated `chunk` rows at a time (bounded memory, and the batch shapes the update reuses)."""
    if chunk is None:
        return denoiser

    def run(x: Tensor, sigma: Tensor, cond: Any) -> Tensor:
        if x.shape[0] <= chunk:
            return denoiser(x, sigma, cond)
        parts = [
            denoiser(x[i : i + chunk], sigma[i : i + chunk], slice_cond(cond, slice(i, i + chunk)))
            for i in range(0, x.shape[0], chunk)
        ]
        return torch.cat(parts)

    return run


def _denoise(denoiser: Denoiser, x: Tensor, sigma: Tensor, cond: Any) -> Tensor:
    denoised = denoiser(x, sigma.to(device=x.device, dtype=torch.float32).expand(x.shape[0]), cond)
    if not isinstance(denoised, Tensor) or denoised.shape != x.shape:
        got = tuple(denoised.shape) if isinstance(denoised, Tensor) else type(denoised).__name__
        raise ValueError(f"denoiser returned {got}, expected a tensor of shape {tuple(x.shape)}")
    return denoised


@dataclass
class Rollout:
    """One rollout batch; N = B·G samples, group-major; k stochastic steps (those with σ_up > 0 are trained)."""

    sample: Tensor  # (N, ...) final x̂0 at σ = 0
    xs: list[Tensor]  # k tensors: state entering step i; xs[0] is (B, ...) when shared, else (N, ...)
    samples: Tensor  # (k, N, ...) the sampled x_{σ_{i+1}} (the RL action)
    log_probs: Tensor  # (N, k) float32 old log-probs (0 for a step with σ_up = 0)
    stds: Tensor  # (k,) σ_up of each stochastic step
    sigmas: Tensor  # (n + 1,) the schedule
    group_size: int
    shared_first_step: bool
    eta: float

    @property
    def num_conditions(self) -> int:
        return self.sample.shape[0] // self.group_size

    @property
    def trained_steps(self) -> list[int]:
        """Stochastic steps with a proper Gaussian (σ_up > 0); a step into σ = 0 is a Dirac and carries no gradient."""
        return [i for i in range(self.stds.shape[0]) if float(self.stds[i]) > 0]


def resolve_stochastic_steps(stochastic_steps: int | str, num_steps: int) -> int:
    """k as an integer in [1, n]; "all" means every step (DDPO-style)."""
    if stochastic_steps == "all":
        return num_steps
    if isinstance(stochastic_steps, bool) or not isinstance(stochastic_steps, int) or not 1 <= stochastic_steps:
        raise ValueError(f"stochastic_steps must be 'all' or an integer >= 1, got {stochastic_steps!r}")
    if stochastic_steps > num_steps:
        raise ValueError(f"stochastic_steps={stochastic_steps} exceeds the {num_steps} sampling steps")
    return stochastic_steps


def initial_noise(shape: tuple[int, ...], sigma_max: Tensor, generator: torch.Generator | None, device) -> Tensor:
    """x_{σ_0} = σ_0·z, z ~ N(0, I)."""
    return sigma_max.to(device) * torch.randn(shape, generator=generator, device=device)


def rollout(
    denoiser: Denoiser,
    x_init: Tensor,
    sigmas: Tensor,
    cond: Any,
    group_size: int,
    stochastic_steps: int = 1,
    generator: torch.Generator | None = None,
    share_first_step: bool = True,
    eta: float = 1.0,
    chunk: int | None = None,
    callback: Callable[[StepInfo], None] | None = None,
    tail_chunk: int | None = None,
) -> Rollout:
    """Roll out G members per condition from the shared x_init (B, ...) with k stochastic steps → `Rollout`.

    `chunk` is the number of conditions per denoiser call in the stochastic steps (× G when per-sample); the
    update evaluates with the same shapes, so its first-epoch ratio is exactly 1. `callback` sees every step
    (at the shared first step the batch is the B conditions, which is where first-step features are taken).
    `tail_chunk` bounds the samples per denoiser call in the deterministic ODE tail (B·G clips otherwise: 1024
    frames at the paper's B = G = 8); it is under inference mode and changes no log-prob.
    """
    check_sigmas(sigmas)
    n = len(sigmas) - 1
    k = resolve_stochastic_steps(stochastic_steps, n)
    if x_init.ndim < 1:
        raise ValueError("x_init needs a batch dimension (B, ...)")
    g = group_size
    if g < 1:
        raise ValueError(f"group_size must be >= 1, got {g}")
    sigmas = sigmas.to(device=x_init.device, dtype=torch.float32)
    cond_g = expand_cond(cond, g)
    den_b = chunked(denoiser, chunk)
    den_n = chunked(denoiser, None if chunk is None else chunk * g)
    xs: list[Tensor] = []
    samples, log_probs, stds = [], [], []

    def draw(shape: tuple[int, ...]) -> Tensor:
        return torch.randn(shape, generator=generator, device=x_init.device, dtype=x_init.dtype)

    with torch.no_grad():
        x = x_init
        for i in range(k):
            s, s_next = sigmas[i], sigmas[i + 1]
            if i == 0 and share_first_step:
                denoised = _denoise(den_b, x, s, cond)  # B forwards: the mean is shared by the group
                if callback is not None:
                    callback(StepInfo(i, x, s, s_next, denoised, stochastic=True))
                step = ancestral_step(x, denoised, s, s_next, torch.zeros_like(x), eta)
                mean = step.mean.repeat_interleave(g, dim=0)  # (N, ...)
                xs.append(x)
            else:
                if i == 0:
                    x = x.repeat_interleave(g, dim=0)  # (N, ...) the reference way: G copies of x_{σ_0}
                denoised = _denoise(den_n, x, s, cond_g)
                if callback is not None:
                    callback(StepInfo(i, x, s, s_next, denoised, stochastic=True))
                step = ancestral_step(x, denoised, s, s_next, torch.zeros_like(x), eta)
                mean = step.mean
                xs.append(x)
            x_next = mean + step.std * draw(mean.shape)
            std = step.std.reshape(()).float()
            stds.append(std)
            if float(std) > 0:
                log_probs.append(gaussian_log_prob(x_next, mean, std))
            else:  # the step into σ = 0 is deterministic (a Dirac): log-prob 0 by convention
                log_probs.append(torch.zeros(mean.shape[0], device=x.device))
            samples.append(x_next)
            x = x_next
    if k < n:
        with torch.inference_mode():
            x = euler_sample(chunked(denoiser, tail_chunk), x, sigmas[k:], cond_g, callback=callback, step_offset=k)
        x = x.clone()  # a normal tensor again (inference tensors cannot enter autograd later)
    return Rollout(
        sample=x,
        xs=xs,
        samples=torch.stack(samples),
        log_probs=torch.stack(log_probs, dim=1),
        stds=torch.stack(stds),
        sigmas=sigmas,
        group_size=g,
        shared_first_step=share_first_step,
        eta=eta,
    )
