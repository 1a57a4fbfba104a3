"""A seeded tiny VPM and a latent cache of synthetic windows on disk: the input of the stage tests."""

from __future__ import annotations

from pathlib import Path

import torch

from vampo.data.latents import encode_windows
from vampo.models import VideoPredictionModel
from vampo.models.presets import TINY_VPM
from vampo.models.synthetic import SyntheticWindows
from vampo.models.vae import encode_video, frames_to_tensor


def vpm_and_cache(root: Path, n: int, num_frames: int = 2) -> VideoPredictionModel:
    """A seeded tiny VPM (with its VAE) saved to root/vpm and a latent cache of `n` synthetic windows of
    `num_frames` frames at root/c."""
    torch.manual_seed(0)
    vpm = VideoPredictionModel.from_config(TINY_VPM).eval()
    vpm.save_pretrained(root / "vpm")

    @torch.no_grad()
    def enc(frames):
        return encode_video(vpm.vae, frames_to_tensor(frames, 64))

    encode_windows(SyntheticWindows(n=n, num_frames=num_frames, size=64), enc, root / "c", shard_size=8)
    return vpm
