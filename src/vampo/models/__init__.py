"""The video action model: VAE, SVD VPM (EDM v-pred), first-step feature hooks, Video Former, AGM, presets.

Names are imported lazily (PEP 562) so that `vampo.models.cli` — and with it `vampo --help` — does not
import torch/diffusers.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ActionGenerationModel": "agm",
    "ActionTransformer": "agm",
    "FirstStep": "features",
    "camera_tokens": "features",
    "capture_features": "features",
    "feature_tokens": "features",
    "first_step": "features",
    "VideoActionPolicy": "policy",
    "AGMConfig": "presets",
    "ConditioningConfig": "presets",
    "PolicyConfig": "presets",
    "UNetConfig": "presets",
    "VAEConfig": "presets",
    "VideoFormerConfig": "presets",
    "VPMConfig": "presets",
    "policy_preset": "presets",
    "vpm_preset": "presets",
    "CLIPText": "text",
    "SentenceEmbeddingText": "text",
    "build_text_encoder": "text",
    "build_vae": "vae",
    "decode": "vae",
    "encode": "vae",
    "encode_video": "vae",
    "frames_to_tensor": "vae",
    "load_vae": "vae",
    "VideoFormer": "video_former",
    "VideoPredictionModel": "vpm",
    "build_unet": "vpm",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"vampo.models.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'vampo.models' has no attribute {name!r}")
