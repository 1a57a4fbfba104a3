"""Stage 3: GRPO post-training of the VPM (`vampo post-train`), as a function of a typed config.

Builds the policy (the built-in toy denoiser, a fresh tiny VPM, or a diffusers-layout VPM checkpoint), the
conditions (synthetic latents or a latent cache), runs `vampo.rl.trainer.fit` (single process or under torchrun),
and on rank 0 writes the run folder: `config.yaml`, `metrics.jsonl`, `checkpoint/`, `policy/` (final weights),
`reward.png`, `heldout_l1.png` and `summary.json` (held-out L1 before vs after, paired bootstrap 95 % interval).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vampo.rl.distributed import DistInfo, init_distributed, reduce_float, shutdown_distributed
from vampo.rl.toy import SyntheticLatents, ToySize, toy_policy, vpm_cond
from vampo.rl.trainer import Batch, FitConfig, GRPOConfig, GRPOTrainer, collate, fit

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
    pretrain_steps: int = 200  # SFT (EDM denoising loss) warm start, so that GRPO starts from a sensible VPM
    pretrain_lr: float = 2e-3  # Adam lr of the warm start
    pretrain_batch: int = 16  # clips per SFT step

    def size_cfg(self) -> ToySize:
        return ToySize(self.frames, self.channels, self.size, self.text_dim, self.hidden, self.num_tasks)


@dataclass
class PostTrainConfig:
    """`vampo post-train`: algorithm (grpo), run loop (fit), model and data sources."""

    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    fit: FitConfig = field(default_factory=FitConfig)
    # "toy" (built-in conv denoiser), "tiny_vpm" (a fresh tiny SVD VPM), "shipped" (the packaged base VPM),
    # or a diffusers-layout VPM folder.
    policy: str = "toy"
    # Latent cache folder of training windows (vampo.data.latents); None = synthetic latents (toy sizes).
    latents: str | None = None
    # Held-out latent cache; None = the last `eval_size` windows of `latents` (or a synthetic set).
    heldout_latents: str | None = None
    # Held-out conditions evaluated every fit.eval_every iterations (same conditions, same noise).
    eval_size: int = 16
    toy: ToyConfig = field(default_factory=ToyConfig)
    # "auto" (cuda if available), "cpu" or "cuda".
    device: str = "auto"
    # Also write TensorBoard event files.
    tensorboard: bool = False
    # torch CPU threads per process; None = torch's default (toy models run fastest, and steadiest, on 1).
    cpu_threads: int | None = None


# ---- building blocks -------------------------------------------------------------------------------------------


def _device(name: str, info: DistInfo | None = None) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and info is not None and info.enabled:
        return torch.device(f"cuda:{info.local_rank}")
    return torch.device(name)


def build_policy(cfg: PostTrainConfig) -> nn.Module:
    """The denoiser to post-train, per `cfg.policy`."""
    if cfg.policy == "toy":
        return toy_policy(cfg.toy.size_cfg(), seed=cfg.grpo.seed)
    from vampo.models.presets import vpm_preset  # the models concern; imported only when used
    from vampo.models.vpm import VideoPredictionModel

    if cfg.policy == "tiny_vpm":
        with torch.random.fork_rng():
            torch.manual_seed(cfg.grpo.seed)
            return VideoPredictionModel.from_config(vpm_preset("tiny"), with_vae=False)
    if cfg.policy == "shipped":
        from vampo.models.assets import shipped_policy_dir

        path = shipped_policy_dir() / "vpm"
    else:
        path = Path(cfg.policy)
    if not path.is_dir():
        raise FileNotFoundError(f"post-train config key 'policy': VPM checkpoint folder not found: {path}")
    # The VAE (when the folder has one) travels with the post-trained checkpoint, so that `policy/` is a
    # complete VPM folder that `vampo evaluate vpm=` and `vampo train-agm vpm=` take as is.
    return VideoPredictionModel.from_pretrained(path, with_vae=cfg.grpo.reward == "pixel" or (path / "vae").is_dir())


def _open_latent_cache(path: str) -> Any:
    try:
        from vampo.data import latents as latent_cache  # the data concern's reader
    except ImportError as e:
        raise ValueError(
            f"post-train config key 'latents' = {path!r}: the latent cache reader vampo.data.latents is not "
            "available in this install"
        ) from e
    return latent_cache.LatentDataset(path)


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
            SyntheticLatents(cfg.toy.dataset_size, size, seed=cfg.grpo.seed),
            SyntheticLatents(cfg.eval_size, size, seed=cfg.grpo.seed + 7919),
        )
    train = _open_latent_cache(cfg.latents)
    if cfg.heldout_latents is not None:
        return train, _open_latent_cache(cfg.heldout_latents)
    n = len(train)
    if n <= cfg.eval_size:
        raise ValueError(f"{cfg.latents}: {n} windows, not more than eval_size={cfg.eval_size}; set heldout_latents")
    return _Subset(train, list(range(n - cfg.eval_size))), _Subset(train, list(range(n - cfg.eval_size, n)))


def pretrain_toy(policy: nn.Module, dataset: Any, cfg: ToyConfig, seed: int, device: torch.device) -> float:
    """SFT warm start with the EDM denoising loss (DESIGN.md §1 stage 1) → the last loss; deterministic in seed."""
    from vampo.diffusion import denoising_loss

    if cfg.pretrain_steps <= 0:
        return float("nan")
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.pretrain_lr)
    g = torch.Generator().manual_seed(seed + 31)
    loss = torch.tensor(float("nan"))
    for _ in range(cfg.pretrain_steps):
        idx = torch.randint(len(dataset), (cfg.pretrain_batch,), generator=g).tolist()
        batch = collate([dataset[i] for i in idx], vpm_cond, device)
        loss = denoising_loss(policy, batch.latents, batch.cond, policy.pre, generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return float(loss.detach())


def _plot(rows: list[dict[str, Any]], key: str, ylabel: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), int | float)]
    if not pts:
        return
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o" if len(pts) < 30 else None)
    ax.set_xlabel("GRPO iteration")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    """Run the post-training stage into `out`; returns the summary (rank 0's; other ranks get theirs too)."""
    from vampo.runlog import RunLog

    out = Path(out)
    cfg.grpo.validate()
    if cfg.cpu_threads is not None:
        if cfg.cpu_threads < 1:
            raise ValueError(f"post-train config key 'cpu_threads': must be >= 1, got {cfg.cpu_threads}")
        torch.set_num_threads(cfg.cpu_threads)
    info = init_distributed("cuda" if _device(cfg.device).type == "cuda" else "cpu")
    finished = False
    try:
        device = _device(cfg.device, info)
        info = dataclasses.replace(info, device=str(device) if device.type == "cuda" else "cpu")
        dataset, heldout_set = build_datasets(cfg)
        policy = build_policy(cfg).to(device)
        if cfg.policy == "toy":
            # Deterministic, so every rank (and a resumed run) rebuilds the same initial = reference policy;
            # the trainer then broadcasts rank 0's weights and a resume loads the checkpoint over them.
            pretrain_toy(policy, dataset, cfg.toy, cfg.grpo.seed, device)
        trainer = GRPOTrainer(
            policy, cfg.grpo, device=device, info=info, reward_kwargs=_reward_kwargs(cfg, policy, dataset)
        )
        heldout = _heldout_batch(heldout_set, cfg.eval_size, device)
        runlog = RunLog(out, cfg, enabled=info.is_main, tensorboard=cfg.tensorboard)
        try:
            rows = fit(trainer, dataset, vpm_cond, cfg.fit, out=out, heldout=heldout, resume=resume, runlog=runlog)
            sync = param_sync_max_diff(trainer.params, info)
            if info.enabled and info.is_main:
                runlog.log(step=trainer.step, param_sync_max_diff=sync, world_size=info.world_size)
        finally:
            runlog.close()
        summary: dict[str, Any] = {}
        if info.is_main:
            from vampo.runlog import read_metrics

            all_rows = read_metrics(out / "metrics.jsonl") if (out / "metrics.jsonl").exists() else rows
            _plot(all_rows, "reward_mean", "reward (mean over samples)", out / "reward.png")
            _plot(all_rows, "heldout_l1", "held-out latent L1", out / "heldout_l1.png")
            summary = {**summarize(all_rows), "world_size": info.world_size, "param_sync_max_diff": sync}
            (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            _save_policy(trainer, out / "policy")
        finished = True
        return summary
    finally:
        shutdown_distributed(barrier=finished)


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


def _heldout_batch(dataset: Any, n: int, device: torch.device) -> Batch | None:
    n = min(n, len(dataset))
    return collate([dataset[i] for i in range(n)], vpm_cond, device) if n > 0 else None


def param_sync_max_diff(params: list[nn.Parameter], info: DistInfo) -> float:
    """max |θ_rank − θ_rank0| over ranks and parameters (0 when the ranks stayed in sync)."""
    if not info.enabled:
        return 0.0
    import torch.distributed as dist

    flat = torch.cat([p.detach().reshape(-1) for p in params]).to(info.device)
    ref = flat.clone()
    dist.broadcast(ref, src=0)
    return reduce_float(float((flat - ref).abs().max()), info, "max")


def _save_policy(trainer: GRPOTrainer, path: Path) -> None:
    """Final weights (EMA if enabled): `save_pretrained` for a VPM, else policy.safetensors."""
    with trainer.ema_weights():
        if hasattr(trainer.policy, "save_pretrained"):
            trainer.policy.save_pretrained(path)
        else:
            from safetensors.torch import save_file

            path.mkdir(parents=True, exist_ok=True)
            weights = {k: v.detach().contiguous().cpu() for k, v in trainer.policy.state_dict().items()}
            save_file(weights, path / "policy.safetensors")
