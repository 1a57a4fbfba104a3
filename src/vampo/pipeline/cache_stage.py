"""What the stages that train on a latent cache share (pretrain-vpm, train-agm): the cache, its held-out part, the
CLIP text folder, the loop — one config shape, and one way to open it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from vampo.train import LoopConfig


@dataclass
class CacheStageConfig:
    """The data and loop part of a stage that trains on a latent cache (`vampo encode`)."""

    # Latent cache folder of training windows.
    latents: str = ""
    # A separate held-out latent cache (e.g. the validation split); when set, all of `latents` is trained on.
    heldout_latents: str | None = None
    # Windows held out for the stage's evaluation (0 = none): the first N of `heldout_latents`, else the last N of
    # `latents` (kept out of training). Evaluated every loop.eval_every steps and after the last.
    heldout: int = 16
    # Local CLIP text model folder, for VPMs conditioned on CLIP (svd, vpp); MiniLM VPMs read `lang_emb`.
    clip_path: str | None = None
    loop: LoopConfig = field(default_factory=LoopConfig)


def open_cache(cfg: CacheStageConfig, stage: str, dataset: Any = None) -> tuple[Any, int, Any, list[int]]:
    """(training dataset, training windows, held-out dataset, held-out indices) of `cfg`, checked."""
    from vampo.data.latents import open_latents, split_heldout

    cfg.loop.validate(stage)
    if cfg.heldout < 0:
        raise ValueError(f"{stage} config key 'heldout' must be >= 0, got {cfg.heldout}")
    dataset = dataset if dataset is not None else open_latents(cfg.latents, stage)
    train_n, eval_ds, held = split_heldout(dataset, cfg.heldout_latents, cfg.heldout)
    return dataset, train_n, eval_ds, held


def require_clips(dataset: Any, stage: str, path: str | None) -> None:
    """A VPM stage learns clips: refuse a cache of one-frame windows (`vampo encode num_frames=1`, an AGM-only cache)
    instead of training a video model on stills."""
    if len(dataset) and int(dataset[0]["latents"].shape[0]) < 2:
        raise ValueError(f"{stage}: the latent cache {path} holds windows of 1 frame (encoded with num_frames=1, "
                         "for train-agm only); the VPM learns clips: encode with num_frames >= 2")  # fmt: skip
