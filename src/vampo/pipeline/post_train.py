"""Stage 3: GRPO post-training of the VPM (`vampo post-train`), as a function of a typed config.

Builds the policy (the built-in toy denoiser, a fresh tiny VPM, or a diffusers-layout VPM checkpoint), the
conditions (synthetic latents or a latent cache), and runs the GRPO step (`vampo.rl.grpo`) in the training
chassis (`vampo.train`, single process or under torchrun). Rank 0 writes the run folder: `run.json`,
`config.yaml`, `metrics.jsonl`, `checkpoints/`, `policy/` (final weights, the EMA when on), `reward.png`,
`heldout_l1.png` and `summary.json` (held-out L1 before vs after, paired bootstrap 95 % interval).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vampo.models.lora import LoRAConfig, add_lora, lora_parameter_count, merge_lora
from vampo.models.text import SentenceEmbeddingText, TextEncoder, cond_from_batch
from vampo.pipeline.report import plot_curve
from vampo.rl.grpo import GRPO, Batch, ConditionSampler, GRPOConfig, collate
from vampo.rl.toy import SyntheticLatents, ToySize, toy_policy
from vampo.train import LoopConfig, Trainer, read_metrics
from vampo.train.stage import stage_run

log = logging.getLogger(__name__)

STAGE = "post_train"


@dataclass
class ToyConfig:
    """The built-in toy denoiser and synthetic latents (tests, smoke runs, CPU)."""

    frames: int = 4  # F
    channels: int = 2  # C
    size: int = 8  # h = w
    text_dim: int = 16  # D of lang_emb
    hidden: int = 16  # conv width
    num_tasks: int = 4  # distinct motions
    dataset_size: int = 64  # training clips
    # SFT (EDM denoising loss) warm start, so that GRPO starts from a sensible VPM; null = none. Run by the chassis
    # without a run folder (it is rebuilt identically on every rank and on resume).
    pretrain: LoopConfig | None = field(default_factory=lambda: LoopConfig(steps=200, batch_size=16, lr=2e-3,
                                                                            grad_clip=0.0, tensorboard=False,
                                                                            progress=False))  # fmt: skip

    def size_cfg(self) -> ToySize:
        return ToySize(self.frames, self.channels, self.size, self.text_dim, self.hidden, self.num_tasks)


def _post_train_loop() -> LoopConfig:
    """GRPO's loop defaults: paper lr 1e-6, B = 8 conditions, a metrics row and held-out L1 before the first and
    every 10 iterations (the summary compares the first and the last)."""
    return LoopConfig(steps=100, batch_size=8, lr=1e-6, log_every=1, eval_every=10, eval_at_start=True,
                      checkpoint_every=50)  # fmt: skip


@dataclass
class PostTrainConfig:
    """`vampo post-train`: the algorithm (grpo), the loop, model and data sources."""

    PRESET_STAGE = STAGE  # `preset: NAME` in a mapping of this config loads configs/{STAGE}_{NAME}.yaml

    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    loop: LoopConfig = field(default_factory=_post_train_loop)
    # "toy" (built-in conv denoiser), "tiny_vpm" (a fresh tiny SVD VPM), "shipped" (the packaged base VPM),
    # or a diffusers-layout VPM folder.
    policy: str = "toy"
    # Latent cache folder of training windows (vampo.data.latents); None = synthetic latents (toy sizes).
    latents: str | None = None
    # Held-out latent cache; None = the last `eval_size` windows of `latents` (or a synthetic set).
    heldout_latents: str | None = None
    # Held-out conditions evaluated every loop.eval_every iterations (same conditions, same noise).
    eval_size: int = 16
    # Seed of the held-out noise: the same x_T at every evaluation, so the L1 changes are paired.
    eval_seed: int = 1234
    # Local CLIP text model folder for a CLIP-conditioned VPM whose folder holds no text_encoder/ (a converted
    # VPP checkpoint holds one); MiniLM VPMs read the cache's `lang_emb`.
    clip_path: str | None = None
    # Low-rank adapters on the UNet's attention projections instead of training all of it (rank 0 = off): the
    # gradients and AdamW state shrink to the adapters'; the saved VPM has them merged (docs/design.md §11).
    lora: LoRAConfig = field(default_factory=LoRAConfig)
    toy: ToyConfig = field(default_factory=ToyConfig)


# ---- building blocks -------------------------------------------------------------------------------------------


def build_policy(cfg: PostTrainConfig) -> nn.Module:
    """The denoiser to post-train, per `cfg.policy`."""
    if cfg.policy == "toy":
        return toy_policy(cfg.toy.size_cfg(), seed=cfg.loop.seed)
    from vampo.models.presets import vpm_preset  # the models concern; imported only when used
    from vampo.models.vpm import VideoPredictionModel

    if cfg.policy == "tiny_vpm":
        with torch.random.fork_rng():
            torch.manual_seed(cfg.loop.seed)
            return VideoPredictionModel.from_config(vpm_preset("tiny"), with_vae=False)
    from vampo.models.assets import shipped_name

    if shipped_name(cfg.policy) is not None:  # the shipped policies share one VPM
        from vampo.models.assets import shipped_policy_dir
        from vampo.models.policy import vpm_dir

        path = vpm_dir(shipped_policy_dir(shipped_name(cfg.policy)))
    else:
        path = Path(cfg.policy)
    if not path.is_dir():
        raise FileNotFoundError(f"post-train config key 'policy': VPM checkpoint folder not found: {path}")
    # The VAE (when the folder has one) travels with the post-trained checkpoint, so that `policy/` is a
    # complete VPM folder that `vampo evaluate vpm=` and `vampo train-agm vpm=` take as is.
    return VideoPredictionModel.from_pretrained(path, with_vae=cfg.grpo.reward == "pixel" or (path / "vae").is_dir())


def build_text_encoder_for(cfg: PostTrainConfig, policy: nn.Module) -> TextEncoder:
    """The text encoder of the policy's conditioning (the toy's `lang_emb` token; a VPM's MiniLM or CLIP)."""
    if cfg.policy == "toy":
        return SentenceEmbeddingText(cfg.toy.text_dim)
    return policy.text_encoder_or(cfg.clip_path)


def _open_latent_cache(path: str) -> Any:
    try:
        from vampo.data import latents as latent_cache  # the data concern's reader
    except ImportError as e:
        raise ValueError(
            f"post-train config key 'latents' = {path!r}: the latent cache reader vampo.data.latents is not "
            "available in this install"
        ) from e
    from vampo.pipeline.cache_stage import require_clips

    dataset = latent_cache.LatentDataset(path)
    require_clips(dataset, "post-train", path)
    return dataset


class _Subset(torch.utils.data.Dataset):
    def __init__(self, base: Any, indices: list[int]):
        self.base, self.indices = base, indices

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        return self.base[self.indices[i]]


def build_datasets(cfg: PostTrainConfig) -> tuple[Any, Any]:
    """(training conditions, held-out conditions); items carry `latents` (F, C, h, w) and `lang_emb` (D,)."""
    if cfg.latents is None:
        size = cfg.toy.size_cfg()
        return (
            SyntheticLatents(cfg.toy.dataset_size, size, seed=cfg.loop.seed),
            SyntheticLatents(cfg.eval_size, size, seed=cfg.loop.seed + 7919),
        )
    train = _open_latent_cache(cfg.latents)
    if cfg.heldout_latents is not None:
        return train, _open_latent_cache(cfg.heldout_latents)
    n = len(train)
    if n <= cfg.eval_size:
        raise ValueError(f"{cfg.latents}: {n} windows, not more than eval_size={cfg.eval_size}; set heldout_latents")
    return _Subset(train, list(range(n - cfg.eval_size))), _Subset(train, list(range(n - cfg.eval_size, n)))


def pretrain_toy(
    policy: nn.Module, dataset: Any, cfg: ToyConfig, seed: int, device: torch.device, cond_fn: Any
) -> float:
    """SFT warm start with the EDM denoising loss (docs/design.md §1 stage 1) → the last loss; deterministic in seed.

    A chassis run without a run folder: nothing to resume, it is rebuilt identically on every rank and on resume.
    """
    from vampo.diffusion import denoising_loss

    if cfg.pretrain is None:
        return float("nan")
    trainer = Trainer(cfg.pretrain, policy, desc="toy warm start")
    g = torch.Generator(device=device).manual_seed(seed + 31)  # one stream over all steps (not the per-step one)

    def loss_fn(step: int, _: torch.Generator):
        idx = torch.randint(len(dataset), (cfg.pretrain.batch_size,), generator=g, device=device).tolist()
        batch = collate([dataset[i] for i in idx], cond_fn, device)
        return denoising_loss(policy, batch.latents, batch.cond, policy.pre, generator=g), {}, len(idx)

    return float(trainer.fit(trainer.supervised(loss_fn))["loss"])


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Held-out L1 of the first vs the last evaluation (paired per sample) with a bootstrap 95 % interval."""
    evals = [r for r in rows if "heldout_l1_per_sample" in r]
    out: dict[str, Any] = {"iterations": max((r["step"] for r in rows), default=0)}
    if len(evals) >= 2:
        from vampo.eval.protocol import paired_bootstrap_diff

        first, last = evals[0], evals[-1]
        out.update(
            heldout_l1_before=first["heldout_l1"],
            heldout_l1_after=last["heldout_l1"],
            heldout_step_before=first["step"],
            heldout_step_after=last["step"],
            heldout_l1_change=paired_bootstrap_diff(first["heldout_l1_per_sample"], last["heldout_l1_per_sample"]),
        )
    return out


# ---- the stage -------------------------------------------------------------------------------------------------


def post_train(cfg: PostTrainConfig, out: str | Path, resume: bool = False) -> dict[str, Any]:
    """Run the post-training stage into `out`; returns the summary (rank 0's; other ranks get an empty one)."""
    out = Path(out)
    cfg.loop.validate(STAGE)
    cfg.grpo.validate(cfg.loop.batch_size, cfg.loop.grad_accum)
    if cfg.eval_size < 0:
        raise ValueError(f"post-train config key 'eval_size' must be >= 0, got {cfg.eval_size}")
    cfg.lora.validate("post-train")
    if cfg.lora.rank and cfg.policy == "toy":
        raise ValueError("post-train config key 'lora.rank': LoRA adapts a VPM's UNet; policy=toy has none")
    with stage_run(out, STAGE, cfg, cfg.loop, resume) as sr:
        info, device, run = sr.info, sr.device, sr.run
        dataset, heldout_set = build_datasets(cfg)
        policy = build_policy(cfg).to(device)
        if cfg.lora.rank:
            n = add_lora(policy.unet, cfg.lora, cfg.loop.seed)
            log.info("LoRA rank %d on %d projections: %d trainable parameters", cfg.lora.rank, n,
                     lora_parameter_count(policy.unet))  # fmt: skip
        text_encoder = build_text_encoder_for(cfg, policy).to(device)

        def cond_fn(batch: dict[str, Any]) -> dict[str, torch.Tensor]:
            return cond_from_batch(batch, text_encoder, device)

        if cfg.policy == "toy":
            # Deterministic, so every rank (and a resumed run) rebuilds the same initial = reference policy;
            # the trainer then broadcasts rank 0's weights and a resume loads the checkpoint over them.
            pretrain_toy(policy, dataset, cfg.toy, cfg.loop.seed, device, cond_fn)
        trainer = Trainer(cfg.loop, policy, run=run, info=info, desc="post-train")
        grpo = GRPO(policy, cfg.grpo, trainer, reward_kwargs=_reward_kwargs(cfg, policy, dataset))
        heldout = _heldout_batch(heldout_set, cfg.eval_size, cond_fn, device)
        sampler = ConditionSampler(len(dataset), cfg.loop.batch_size, cfg.loop.seed, info)

        def step_fn(step: int, _: torch.Generator) -> dict[str, Any]:
            indices = sampler.indices(step)
            return grpo.iteration(step, collate([dataset[i] for i in indices], cond_fn, device, keys=indices))

        def eval_fn(step: int) -> dict[str, Any]:
            return grpo.evaluate(heldout, cfg.eval_seed)

        last = trainer.fit(step_fn, eval_fn if heldout is not None else None, resume=resume, stateful=grpo)
        summary: dict[str, Any] = {}
        if info.is_main:
            all_rows = read_metrics(out / "metrics.jsonl") if (out / "metrics.jsonl").exists() else []
            plot_curve(all_rows, "reward_mean", "reward (mean over samples)", out / "reward.png")
            plot_curve(all_rows, "heldout_l1", "held-out latent L1", out / "heldout_l1.png")
            summary = {**summarize(all_rows), "world_size": info.world_size,
                       "param_sync_max_diff": last.get("param_sync_max_diff", 0.0)}  # fmt: skip
            (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            _save_policy(policy, out / "policy")  # the module holds the EMA weights after fit (when on)
        run.finish()
    return summary


def _reward_kwargs(cfg: PostTrainConfig, policy: nn.Module, dataset: Any) -> dict[str, Any]:
    """Extra arguments of the reward: the pixel reward decodes whole clips with the VPM's VAE."""
    if cfg.grpo.reward != "pixel":
        return {}
    vae = getattr(policy, "vae", None)
    if vae is None:
        raise ValueError(f"post-train config key 'grpo.reward' = 'pixel' needs a VPM with a VAE; policy={cfg.policy!r}")
    from vampo.models.vae import decode

    frames = int(torch.as_tensor(dataset[0]["latents"]).shape[0])
    # pixel_consistency decodes the (N·F) frames `chunk` at a time: chunk = F is one clip per call, as the
    # temporal decoder needs.
    return {"decode": lambda z: decode(vae, z[None])[0], "chunk": frames}


def _heldout_batch(dataset: Any, n: int, cond_fn: Any, device: torch.device) -> Batch | None:
    n = min(n, len(dataset))
    return collate([dataset[i] for i in range(n)], cond_fn, device) if n > 0 else None


def _save_policy(policy: nn.Module, path: Path) -> None:
    """Final weights: `save_pretrained` for a VPM (LoRA adapters merged into the UNet), else policy.safetensors."""
    if hasattr(policy, "unet"):
        merge_lora(policy.unet)
    if hasattr(policy, "save_pretrained"):
        policy.save_pretrained(path)
    else:
        from safetensors.torch import save_file

        path.mkdir(parents=True, exist_ok=True)
        weights = {k: v.detach().contiguous().cpu() for k, v in policy.state_dict().items()}
        save_file(weights, path / "policy.safetensors")
