"""Fixtures of the stage tests: a tiny VPM and a latent cache on disk."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vampo.data.latents import encode_windows
from vampo.models import VideoPredictionModel
from vampo.models.presets import TINY_VPM
from vampo.models.synthetic import SyntheticWindows
from vampo.models.vae import encode_video, frames_to_tensor


@pytest.fixture(scope="session")
def cache(tmp_path_factory) -> Path:
    """A seeded tiny VPM (with its VAE) at root/vpm and a latent cache of 8 synthetic windows at root/c."""
    root = tmp_path_factory.mktemp("kill")
    torch.manual_seed(0)
    vpm = VideoPredictionModel.from_config(TINY_VPM).eval()
    vpm.save_pretrained(root / "vpm")

    @torch.no_grad()
    def enc(frames):
        return encode_video(vpm.vae, frames_to_tensor(frames, 64))

    encode_windows(SyntheticWindows(n=8, num_frames=2, size=64), enc, root / "c", shard_size=8)
    return root
