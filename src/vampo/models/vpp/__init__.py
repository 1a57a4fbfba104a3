"""VPP's heads with VPP's functions and parameter names, so that its released policy checkpoints load unchanged.

`VPPVideoFormer` (its `Video_Former_3D`), `VPPDiffusionTransformer` (the network inside its `GCDenoiser`) and
`OpenAICLIPText` (the CLIP text tower that embeds its goal); docs/design.md §4, §8. Names are imported lazily
(PEP 562), as in `vampo.models`.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "VPPVideoFormer": "video_former",
    "UNUSED_VPP_KEYS": "transformer",
    "VPPDiffusionTransformer": "transformer",
    "OpenAICLIPText": "clip_text",
    "UNUSED_CLIP_PREFIXES": "clip_text",
    "tokenize": "clip_text",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"vampo.models.vpp.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'vampo.models.vpp' has no attribute {name!r}")
