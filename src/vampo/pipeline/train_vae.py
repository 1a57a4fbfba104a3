"""Train the tiny VAE on benchmark frames (`vampo train-vae`): L1 + MSE reconstruction + β·KL.

After training, the scaling factor is set to 1/std of the posterior means on a sample of frames (the SD/SVD
recipe), so that scaled latents have unit variance, as the VPM's σ_data = 1 assumes.
Runs in the training chassis (`vampo.train`): OUT/run.json, config.yaml, metrics.jsonl, tb/, checkpoints/
(resumable) and OUT/vae/ (diffusers layout).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.utils.data import Dataset

from vampo.models.presets import vpm_preset
from vampo.models.vae import build_vae, frames_to_tensor
from vampo.train import LoopConfig, Trainer, sample_indices
from vampo.train.stage import stage_run

log = logging.getLogger(__name__)

STAGE = "train_vae"


@dataclass
class TrainVAEConfig:
    """`vampo train-vae`: the VAE preset, the frames to train on and the loss weights."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # VPM preset whose VAE config is trained (tiny); the VAE's sample_size sets the frame resize.
    model: str = "tiny"
    # CALVIN-layout split folder read through vampo.data.calvin.CalvinWindows.
    data: str = ""
    # Cameras whose frames are trained on (the gripper view goes through the same VAE in VPP).
    cameras: tuple[str, ...] = ("rgb_static", "rgb_gripper")
    # Weight of the KL term (small: a near-deterministic autoencoder, like SD's 1e-6).
    kl_weight: float = 1e-6
    # Frames used to estimate the latent std for the scaling factor.
    scale_samples: int = 256
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(lr=1e-3, batch_size=16, steps=500))


def _frames(ds: Dataset, idx: list[int], cameras: tuple[str, ...], size: int) -> torch.Tensor:
    """(N·n_cams, 3, S, S) float frames (frame 0 of each window) in [−1, 1]."""
    out = []
    for i in idx:
        item = ds[i]
        for cam in cameras:
            f = torch.as_tensor(item[cam])
            out.append(frames_to_tensor(f[0] if f.ndim == 4 else f, size))
    return torch.stack(out)


def train_vae(cfg: TrainVAEConfig, out: str | Path, resume: bool = False, dataset: Dataset | None = None):
    """Run the stage; returns the final metrics (incl. the fitted scaling factor and held-in recon L1)."""
    out = Path(out)
    cfg.loop.validate(STAGE)
    if not cfg.cameras:
        raise ValueError("train-vae config key 'cameras' is empty: give rgb_static and/or rgb_gripper")
    if dataset is None:
        if not cfg.data:
            raise ValueError("train-vae config key 'data' is empty: give a CALVIN-layout split folder")
        from vampo.data.calvin import CalvinWindows

        dataset = CalvinWindows(cfg.data, num_frames=1, frame_stride=1, action_chunk=1, annotated_only=False)
    vcfg = vpm_preset(cfg.model).vae
    n = len(dataset)
    per = max(1, cfg.loop.batch_size // len(cfg.cameras))
    with stage_run(out, STAGE, cfg, cfg.loop, resume) as sr:
        device, frames = sr.device, sr.shard(range(n))  # this rank's frames
        with torch.random.fork_rng():
            torch.manual_seed(cfg.loop.seed)
            vae = build_vae(vcfg).to(device)
        trainer = Trainer(cfg.loop, vae, run=sr.run, info=sr.info, desc="train-vae")

        def loss_fn(i: int, g: torch.Generator):
            x = _frames(dataset, [frames[r] for r in sample_indices(len(frames), per, g)], cfg.cameras,
                        vcfg.sample_size).to(device)  # fmt: skip
            post = vae.encode(x).latent_dist
            z = post.mean + post.std * torch.randn(post.mean.shape, generator=g, device=device)
            rec = vae.decode(z).sample
            l1, mse = (rec - x).abs().mean(), ((rec - x) ** 2).mean()
            kl = post.kl().mean() / x[0].numel()
            loss = l1 + mse + cfg.kl_weight * kl
            return loss, {"recon_l1": float(l1.detach()), "kl": float(kl.detach())}, x.shape[0]

        metrics = trainer.fit(trainer.supervised(loss_fn), resume=resume)
        with torch.no_grad():
            g = torch.Generator(device=device).manual_seed(cfg.loop.seed + 1)
            idx = sample_indices(n, max(1, cfg.scale_samples // len(cfg.cameras)), g)
            zs = torch.cat([vae.encode(_frames(dataset, idx[j : j + 32], cfg.cameras, vcfg.sample_size).to(device))
                            .latent_dist.mode() for j in range(0, len(idx), 32)])  # fmt: skip
            scale = float(1 / zs.std())
        vae.register_to_config(scaling_factor=scale)
        if sr.info.is_main:
            vae.save_pretrained(str(out / "vae"), safe_serialization=True)
        metrics["scaling_factor"] = scale
        sr.run.finish()
    return metrics
