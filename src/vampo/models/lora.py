"""Low-rank adapters on the VPM's attention projections (LoRA, Hu et al. 2021; docs/design.md §11).

    y = W x + (α / r) · B A x,   A ∈ R^{r×d_in} (Kaiming-uniform), B ∈ R^{d_out×r} = 0 at the start

so the adapted model starts as the base model exactly; only A and B train (optimizer state and gradients for a
fraction of a percent of SVD's 1.5 B parameters). `merge_lora` folds B A into W and puts plain `nn.Linear`s back,
so the saved VPM folder is an ordinary diffusers one that loads without vampo's LoRA code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass
class LoRAConfig:
    """Which projections get adapters, and their size."""

    # Rank r of every adapter; 0 = off (the whole UNet trains).
    rank: int = 0
    # Scale α of the update (α / r multiplies B A); 0 = α = r, i.e. a scale of 1.
    alpha: float = 0.0
    # Linear layers adapted, by the end of their module name: the attention projections of every
    # (spatial and temporal) transformer block of the UNet, as the diffusers/peft LoRA recipes do.
    targets: tuple[str, ...] = ("to_q", "to_k", "to_v", "to_out.0")

    def validate(self, stage: str = "post-train") -> None:
        if self.rank < 0:
            raise ValueError(f"{stage} config key 'lora.rank': must be >= 0 (0 = off), got {self.rank}")
        if self.alpha < 0:
            raise ValueError(f"{stage} config key 'lora.alpha': must be >= 0 (0 = rank), got {self.alpha}")
        if self.rank and not self.targets:
            raise ValueError(f"{stage} config key 'lora.targets' is empty: name the linear layers to adapt")


class LoRALinear(nn.Module):
    """`base(x) + (α/r)·x Aᵀ Bᵀ`, with `base` frozen."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float, generator: torch.Generator | None = None):
        super().__init__()
        self.base = base.requires_grad_(False)
        self.scale = (alpha or rank) / rank
        w = base.weight
        self.lora_A = nn.Parameter(torch.empty(rank, base.in_features, device=w.device, dtype=w.dtype))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, rank, device=w.device, dtype=w.dtype))
        bound = 1 / math.sqrt(base.in_features)  # nn.Linear's (and peft's) Kaiming-uniform bound for a = √5
        with torch.no_grad():
            self.lora_A.uniform_(-bound, bound, generator=generator)

    def forward(self, x: Tensor) -> Tensor:
        delta = (x.to(self.lora_A.dtype) @ self.lora_A.t()) @ self.lora_B.t()
        return self.base(x) + (self.scale * delta).to(x.dtype)

    @torch.no_grad()
    def merged(self) -> nn.Linear:
        """`base` with W ← W + (α/r)·B A (the same function, one matrix)."""
        self.base.weight += (self.scale * (self.lora_B @ self.lora_A)).to(self.base.weight.dtype)
        return self.base


def _targets(module: nn.Module, targets: tuple[str, ...]) -> list[tuple[nn.Module, str, nn.Linear]]:
    found = []
    for name, m in module.named_modules():
        if isinstance(m, nn.Linear) and any(name == t or name.endswith("." + t) for t in targets):
            parent_name, _, attr = name.rpartition(".")
            found.append((module.get_submodule(parent_name) if parent_name else module, attr, m))
    return found


def add_lora(module: nn.Module, cfg: LoRAConfig, seed: int = 0) -> int:
    """Freeze `module` and put an adapter on each target linear layer; returns how many (an error if none)."""
    cfg.validate()
    found = _targets(module, cfg.targets)
    if not found:
        raise ValueError(f"lora.targets {list(cfg.targets)}: no linear layer of the model ends with these names")
    module.requires_grad_(False)
    device = next(module.parameters()).device
    g = torch.Generator(device=device).manual_seed(seed)  # every rank (and a resumed run) builds the same A
    for parent, attr, linear in found:
        parent._modules[attr] = LoRALinear(linear, cfg.rank, cfg.alpha, g)
    return len(found)


def merge_lora(module: nn.Module) -> int:
    """Fold every adapter of `module` into its base layer (plain `nn.Linear`s again); returns how many."""
    adapters = [(name, m) for name, m in module.named_modules() if isinstance(m, LoRALinear)]
    for name, m in adapters:
        parent_name, _, attr = name.rpartition(".")
        parent = module.get_submodule(parent_name) if parent_name else module
        parent._modules[attr] = m.merged()
    return len(adapters)


def lora_parameter_count(module: nn.Module) -> int:
    """Parameters in the adapters of `module`."""
    return sum(m.lora_A.numel() + m.lora_B.numel() for m in module.modules() if isinstance(m, LoRALinear))
