"""Shared tiny models for the model tests (built once per module; seeded so tests are reproducible)."""

from __future__ import annotations

import pytest
import torch

from vampo.models import VideoActionPolicy, VideoPredictionModel
from vampo.models.presets import TINY_POLICY, TINY_VPM


@pytest.fixture(scope="module")
def tiny_vpm() -> VideoPredictionModel:
    torch.manual_seed(0)
    return VideoPredictionModel.from_config(TINY_VPM).eval()


@pytest.fixture(scope="module")
def tiny_policy(tiny_vpm) -> VideoActionPolicy:
    torch.manual_seed(1)
    return VideoActionPolicy(tiny_vpm, TINY_POLICY).eval()


@pytest.fixture
def make_cond():
    """A factory of tiny-preset VPM conditions {"first_latent": (B, 4, 16, 16), "text": (B, 1, 384)}."""

    def make(batch: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
        g = torch.Generator().manual_seed(seed)
        return {
            "first_latent": torch.randn(batch, 4, 16, 16, generator=g),
            "text": torch.randn(batch, 1, 384, generator=g),
        }

    return make
