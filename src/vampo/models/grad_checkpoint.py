"""Gradient checkpointing where diffusers leaves it out: the temporal transformer blocks of SVD's UNet.

diffusers checkpoints the spatial transformer blocks and the resnets of `UNetSpatioTemporalConditionModel` but
calls each `temporal_transformer_blocks[i]` plainly, so at 16 frames their activations stay in memory through the
backward pass. `checkpoint_temporal_blocks` gives each such block a subclass whose forward runs under
`torch.utils.checkpoint` whenever gradients are being recorded (in train or eval mode, as diffusers ≥ 0.32 does
for its own blocks). Only the class changes: the weights, their names and `state_dict` stay as they are.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

_SUBCLASSES: dict[type, type] = {}


def _checkpointed(cls: type) -> type:
    """`cls` with its forward recomputed in the backward pass (one subclass per class, made once)."""
    if cls not in _SUBCLASSES:

        def forward(self: nn.Module, *args: Any, **kwargs: Any) -> Any:
            if torch.is_grad_enabled():
                return checkpoint(cls.forward, self, *args, use_reentrant=False, **kwargs)
            return cls.forward(self, *args, **kwargs)

        body = {"forward": forward, "_vampo_checkpointed": True}
        _SUBCLASSES[cls] = type(f"Checkpointed{cls.__name__}", (cls,), body)
    return _SUBCLASSES[cls]


def checkpoint_temporal_blocks(module: nn.Module) -> int:
    """Checkpoint every temporal transformer block inside `module`; returns how many were (newly) switched."""
    n = 0
    for m in module.modules():
        blocks = getattr(m, "temporal_transformer_blocks", None)
        if not isinstance(blocks, nn.ModuleList):
            continue
        for block in blocks:
            if not getattr(block, "_vampo_checkpointed", False):
                block.__class__ = _checkpointed(type(block))
                n += 1
    return n
