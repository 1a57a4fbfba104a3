"""Gaussian draws from one generator, or from one generator per batch row (per-chain noise no batch layout changes)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

# One generator for the whole batch, one per row of dim 0, or None (torch's global generator).
Generators = torch.Generator | Sequence[torch.Generator] | None


def randn(shape: Sequence[int], generator: Generators = None, device: torch.device | str | None = None,
          dtype: torch.dtype | None = None) -> Tensor:  # fmt: skip
    """ε ~ N(0, I) of `shape`; with a sequence of generators, row i of dim 0 is drawn from generator i alone, so a
    row's draw does not depend on which other rows share its batch (the evaluation's per-chain noise)."""
    shape = tuple(shape)
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    gens = list(generator)
    if len(gens) != shape[0]:
        raise ValueError(f"{len(gens)} generators for a batch of {shape[0]} rows: pass one per row")
    if not gens:
        return torch.empty(shape, device=device, dtype=dtype)
    return torch.stack([torch.randn(shape[1:], generator=g, device=device, dtype=dtype) for g in gens])


def repeat_rows(generator: Generators, times: int) -> Generators:
    """The generators of a batch repeated `times` along dim 0 (block-major, as `torch.cat([x] * times)`): each row's
    generator then draws its blocks in order. A single generator (or None) is returned as is."""
    if generator is None or isinstance(generator, torch.Generator):
        return generator
    return list(generator) * times
