"""`vampo encode`: a CALVIN-layout split → latent cache (docs/interfaces.md), once, resumable.

The GRPO targets x0 and the AGM's first-frame latents are fixed by this step: every window's static (and
gripper) frames are resized to the VPM's image size (VPP: 256²) and encoded to the posterior mode × scaling factor.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset
from tqdm.auto import tqdm

from vampo.config import config_to_dict
from vampo.models.vae import encode_video, frames_to_tensor, load_vae
from vampo.train import BOOKKEEPING, RunFolder, resolve_device

log = logging.getLogger(__name__)

STAGE = "encode"


@dataclass
class EncodeConfig:
    """`vampo encode`: which split, which VAE, which windows."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # CALVIN-layout split folder (the one holding ep_start_end_ids.npy).
    data: str = ""
    # VAE folder (diffusers layout) — or a VPM folder, whose `vae/` is used, or a policy folder (`vpm/vae/`).
    vae: str = ""
    # Frame side the VAE encodes; 0 = the conditioning of the VPM/policy folder `vae` names (`cond.image_size`,
    # VPP's 256 for a plain SVD/VPP pipeline folder). A bare VAE folder needs it set.
    image_size: int = 0
    # Frames per window F (the VPM's clip length) and the stride between them. `train-agm` reads only a window's
    # first frame (its features come from the VPM's first step), so num_frames=1 makes an AGM-only cache F× cheaper.
    num_frames: int = 8
    frame_stride: int = 1
    # Action chunk K stored with each window (the AGM's target).
    action_chunk: int = 10
    # Only windows inside a language annotation (what the VPM/AGM train on).
    annotated_only: bool = True
    # Start a window at every frame, padding past the annotation's end with its last frame and action (CALVIN's
    # loader pads observations alike). Off, the last (num_frames − 1)·frame_stride frames of every subtask start
    # no window: the AGM never learns how a subtask ends (on the tabletop 52 % of the annotated frames).
    pad_end: bool = False
    # Also encode the gripper camera (`latents_gripper`; the AGM needs it).
    gripper: bool = True
    # Windows per shard file (the unit of resumption) and per VAE batch.
    shard_size: int = 256
    batch_size: int = 16
    # Keep every k-th window (neighbouring windows overlap in F − 1 frames; near-duplicates for training).
    every: int = 1
    # Encode at most this many windows (0 = all), e.g. for smoke runs.
    limit: int = 0
    device: str = "auto"


class _Subsample(Dataset):
    """Windows 0, k, 2k, … of `base`, at most `n` of them."""

    def __init__(self, base: Dataset, every: int, n: int = 0):
        if every < 1:
            raise ValueError(f"encode config key 'every' must be >= 1, got {every}")
        self.base, self.every = base, every
        total = -(-len(base) // every)
        self.n = min(n, total) if n else total

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Any:
        return self.base[i * self.every]


def _vpm_folder(path: Path) -> Path | None:
    """The VPM folder `path` names: itself (unet/ + vae/), a policy folder's `vpm/` or the VPM its
    vampo_policy.json names (`"vpm"`), or None for a bare VAE."""
    from vampo.models.policy import VAMPO_POLICY_JSON, vpm_dir

    candidates = [path, path / "vpm"]
    if not (path / "vpm").is_dir() and (path / VAMPO_POLICY_JSON).is_file():
        candidates.append(vpm_dir(path))  # a policy folder without a copy: its error names a dangling reference
    for folder in candidates:
        if (folder / "vae").is_dir() and ((folder / "unet").is_dir() or (folder / "vampo_vpm.json").is_file()):
            return folder
    return None


def _stored_image_size(cfg: EncodeConfig, vpm_dir: Path | None) -> int:
    if vpm_dir is None:
        raise ValueError(f"encode config key 'image_size' is 0 and vae={cfg.vae!r} is a bare VAE folder with no VPM "
                         "conditioning to take it from: set image_size (VPP: 256)")  # fmt: skip
    from vampo.models.vpm import stored_conditioning

    return stored_conditioning(vpm_dir).image_size


def encode(cfg: EncodeConfig, out: str | Path, resume: bool = False, dataset: Dataset | None = None) -> Path:
    """Write the latent cache of `cfg.data` to `out`; returns the folder."""
    from vampo.data.latents import encode_windows

    out = Path(out)
    device = resolve_device(cfg.device)
    for key in ("num_frames", "frame_stride", "action_chunk", "shard_size", "batch_size", "every"):
        if getattr(cfg, key) < 1:
            raise ValueError(f"encode config key {key!r} must be >= 1, got {getattr(cfg, key)}")
    if cfg.limit < 0:
        raise ValueError(f"encode config key 'limit' must be >= 0, got {cfg.limit}")
    if cfg.image_size < 0:
        raise ValueError(f"encode config key 'image_size' must be >= 0, got {cfg.image_size}")
    if not cfg.vae:
        raise ValueError("encode config key 'vae' is empty: give a VAE (or VPM) folder")
    vpm_dir = _vpm_folder(Path(cfg.vae))
    vae_dir = vpm_dir / "vae" if vpm_dir is not None else Path(cfg.vae)
    vae = load_vae(vae_dir / "vae" if (vae_dir / "vae").is_dir() else vae_dir).to(device)
    size = cfg.image_size or _stored_image_size(cfg, vpm_dir)
    if size % (2 ** (len(vae.config.block_out_channels) - 1)):
        raise ValueError(f"encode: image size {size} is not a multiple of the VAE's downsampling")
    if dataset is None:
        if not cfg.data:
            raise ValueError("encode config key 'data' is empty: give a CALVIN-layout split folder")
        from vampo.data.calvin import CalvinWindows

        dataset = CalvinWindows(
            cfg.data,
            num_frames=cfg.num_frames,
            frame_stride=cfg.frame_stride,
            action_chunk=cfg.action_chunk,
            annotated_only=cfg.annotated_only,
            pad_end=cfg.pad_end,
        )
    if cfg.limit or cfg.every > 1:
        dataset = _Subsample(dataset, cfg.every, cfg.limit)

    @torch.no_grad()
    def encode_frames(frames: torch.Tensor) -> torch.Tensor:
        return encode_video(vae, frames_to_tensor(frames, size).to(device))  # (N, F, C, h, w)

    source = {**config_to_dict(cfg), "image_size": size, "vae_scaling_factor": float(vae.config.scaling_factor)}
    source.pop("device")
    with RunFolder(out, STAGE, cfg, resume=resume, exempt=BOOKKEEPING) as run:
        path = encode_windows(
            dataset,
            encode_frames,
            out,
            shard_size=cfg.shard_size,
            batch_size=cfg.batch_size,
            gripper=cfg.gripper,
            resume=resume,
            source=source,
            progress=lambda it: tqdm(it, desc="encode (shards)", dynamic_ncols=True),
        )
        run.finish()
    return path
