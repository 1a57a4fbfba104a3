"""Stage 1: pretrain the VPM with L_video on a latent cache (`vampo pretrain-vpm`).

    L_video = E_{σ,ε} λ(σ)·||D_θ(x0 + σε, σ, c) − x0||²,  ln σ ~ N(0.7, 1.6²),  λ = (σ²+1)/σ²   (docs/design.md §4)

x0 = the cache's `latents` (B, F, C, h, w); c = {first_latent: x0[:, 0], text: the VPM's text tokens (`lang_emb`
as one token, or the CLIP tokens of the instruction `lang`)}, with the text zeroed for `text_dropout` of the
samples (unconditional branch for classifier-free guidance).
Runs in the training chassis (`vampo.train`): OUT/run.json, config.yaml, metrics.jsonl, tb/, checkpoints/
(resumable) and OUT/vpm/ (diffusers layout).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.utils.data import Dataset

from vampo.diffusion import denoising_loss, karras_sigmas
from vampo.eval.video import latent_metrics, sample_with_fixed_noise
from vampo.models.presets import vpm_preset
from vampo.models.text import cond_from_batch
from vampo.models.vae import load_vae, vae_config_of
from vampo.models.vpm import VideoPredictionModel
from vampo.pipeline.cache_stage import CacheStageConfig, open_cache, require_clips
from vampo.rl.rollout import chunked
from vampo.train import LoopConfig, Trainer, sample_indices
from vampo.train.stage import stage_run

log = logging.getLogger(__name__)

STAGE = "pretrain_vpm"


@dataclass
class PretrainVPMConfig(CacheStageConfig):
    """`vampo pretrain-vpm`: the cache and loop (CacheStageConfig), the model source and the SFT loss settings."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    # VPM preset name (tiny, svd) to initialise from scratch, or a diffusers-layout VPM folder to fine-tune.
    init: str = "tiny"
    # A VAE folder (from `vampo train-vae`) bundled into the saved VPM; None keeps the init's VAE (if any).
    vae: str | None = None
    # Fraction of samples whose text is zeroed (VPP/SVD fine-tuning: 5 %, for classifier-free guidance).
    text_dropout: float = 0.05
    # Sampling steps of the held-out ODE evaluation (the VPM's own schedule when 0).
    eval_steps: int = 0
    # Override the training-σ distribution ln σ ~ N(p_mean, p_std²) of `init` (None keeps its stored
    # `cond.p_mean` / `cond.p_std`); the saved VPM records the values it was trained with.
    p_mean: float | None = None
    p_std: float | None = None
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(lr=1e-4))  # paper fine-tuning lr


def build_vpm(init: str, vae: str | None = None, seed: int = 0) -> VideoPredictionModel:
    """A fresh VPM of preset `init` (seeded) or a loaded checkpoint folder; `vae` replaces its VAE."""
    if Path(init).is_dir():
        vpm = VideoPredictionModel.from_pretrained(init, with_vae=vae is None and (Path(init) / "vae").is_dir())
    else:
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            vpm = VideoPredictionModel.from_config(vpm_preset(init), with_vae=vae is None)
    if vae is not None:
        v = load_vae(vae)
        cfg = vpm.cfg
        cfg = replace(cfg, vae=vae_config_of(v), cond=replace(cfg.cond, first_latent_scale=1 / v.config.scaling_factor))
        vpm = VideoPredictionModel(vpm.unet, cfg, v, vpm.text_encoder)
    return vpm


def with_noise_distribution(
    vpm: VideoPredictionModel, p_mean: float | None, p_std: float | None
) -> VideoPredictionModel:
    """The same weights with ln σ ~ N(p_mean, p_std²) for SFT (None keeps the stored value)."""
    c = vpm.cfg.cond
    new = replace(c, p_mean=c.p_mean if p_mean is None else p_mean, p_std=c.p_std if p_std is None else p_std)
    if new == c:
        return vpm
    if not new.p_std > 0:
        raise ValueError(f"pretrain-vpm config key 'p_std' must be positive, got {new.p_std}")
    log.info(
        "training-σ distribution ln σ ~ N(%g, %g²) (init had N(%g, %g²))", new.p_mean, new.p_std, c.p_mean, c.p_std
    )
    return VideoPredictionModel(vpm.unet, replace(vpm.cfg, cond=new), vpm.vae, vpm.text_encoder)


def drop_text(cond: dict[str, Tensor], p: float, g: torch.Generator) -> dict[str, Tensor]:
    """Zero the text of each sample with probability p (the unconditional prompt is all zeros)."""
    if p <= 0:
        return cond
    keep = (torch.rand(cond["text"].shape[0], generator=g, device=g.device) >= p).to(cond["text"].dtype)
    return {**cond, "text": cond["text"] * keep[:, None, None]}


def _batch(ds: Dataset, idx: list[int]) -> dict[str, Tensor]:
    from vampo.data.latents import collate_latents

    return collate_latents([ds[i] for i in idx])


@torch.no_grad()
def heldout_predictions(
    vpms: dict[str, VideoPredictionModel],
    ds: Dataset,
    indices: list[int],
    num_steps: int = 0,
    seed: int = 0,
    text_encoder: Any = None,
    chunk: int | None = None,
) -> tuple[dict[str, Tensor], Tensor]:
    """ODE predictions (N, F, C, h, w) of every VPM from the SAME x_T on held-out windows, and the expert clips.

    `num_steps` 0 uses each VPM's own schedule, else a Karras schedule of that many steps over its σ range;
    `chunk` bounds the clips per VPM call (None = all N at once; 64 SVD clips in fp32 take ≈ 40 GB).
    """
    if not indices:
        raise ValueError("no held-out windows given")
    batch = _batch(ds, indices)
    preds = {}
    for name, vpm in vpms.items():
        device = next(vpm.parameters()).device
        x0 = batch["latents"].float().to(device)  # (N, F, C, h, w)
        cond = cond_from_batch(batch, text_encoder or vpm.text_encoder_or(), device)
        c = vpm.cfg.cond
        sigmas = karras_sigmas(num_steps, c.sigma_min, c.sigma_max, device=device) if num_steps else vpm.sigmas(device)
        x_T = sigmas[0] * torch.randn(
            x0.shape, generator=torch.Generator(device=device).manual_seed(seed), device=device
        )
        preds[name] = sample_with_fixed_noise(chunked(vpm, chunk), cond, sigmas, x_T).cpu()
    return preds, batch["latents"].float()


def heldout_l1(
    vpm: VideoPredictionModel,
    ds: Dataset,
    indices: list[int],
    seed: int = 0,
    num_steps: int = 0,
    text_encoder: Any = None,
    chunk: int | None = None,
) -> dict[str, float]:
    """Latent L1 of ODE samples vs the expert clip, and of the copy-first-frame baseline, on held-out windows."""
    if not indices:
        return {}
    preds, x0 = heldout_predictions({"vpm": vpm}, ds, indices, num_steps, seed, text_encoder, chunk)
    m = latent_metrics(preds, x0)
    return {"heldout_l1": m["vpm"]["l1"], "heldout_l1_copy_first": m["copy_first_frame"]["l1"]}


def pretrain_vpm(cfg: PretrainVPMConfig, out: str | Path, resume: bool = False, dataset: Dataset | None = None):
    """Run the stage; returns the final metrics (incl. held-out L1 vs copy-first-frame when heldout > 0)."""
    out = Path(out)
    if cfg.eval_steps < 0:
        raise ValueError(f"pretrain-vpm config key 'eval_steps' must be >= 0, got {cfg.eval_steps}")
    if not 0 <= cfg.text_dropout <= 1:
        raise ValueError(f"pretrain-vpm config key 'text_dropout' must be in [0, 1], got {cfg.text_dropout}")
    dataset, train_n, eval_ds, held = open_cache(cfg, "pretrain-vpm", dataset)
    require_clips(dataset, "pretrain-vpm", cfg.latents)
    if cfg.heldout_latents:
        require_clips(eval_ds, "pretrain-vpm", cfg.heldout_latents)
    with stage_run(out, STAGE, cfg, cfg.loop, resume) as sr:
        device = sr.device
        windows = sr.shard(range(train_n))  # this rank's training windows
        vpm = with_noise_distribution(build_vpm(cfg.init, cfg.vae, cfg.loop.seed), cfg.p_mean, cfg.p_std).to(device)
        text_encoder = vpm.text_encoder_or(cfg.clip_path).to(device)
        trainer = Trainer(cfg.loop, vpm.unet, run=sr.run, info=sr.info, desc="pretrain-vpm")

        def loss_fn(i: int, g: torch.Generator):
            batch = _batch(dataset, [windows[r] for r in sample_indices(len(windows), cfg.loop.batch_size, g)])
            x0 = batch["latents"].to(device)
            cond = drop_text(cond_from_batch(batch, text_encoder, device), cfg.text_dropout, g)
            return denoising_loss(vpm, x0, cond, vpm.pre, generator=g), {}, x0.shape[0]

        def evaluate(i: int) -> dict[str, Any]:
            # in chunks of the training batch: a batch that trains fits a forward without gradients
            return heldout_l1(vpm, eval_ds, held, cfg.loop.seed, cfg.eval_steps, text_encoder, cfg.loop.batch_size)

        metrics = trainer.fit(trainer.supervised(loss_fn), evaluate if held else None, resume=resume)
        if sr.info.is_main:
            vpm.save_pretrained(out / "vpm")  # the UNet holds the EMA weights after fit (when on)
        sr.run.finish()
    return metrics
