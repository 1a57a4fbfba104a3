"""`LoopConfig`: the one spelling of every optimisation and bookkeeping knob, used by every training stage.

A stage's config holds a `loop: LoopConfig`; its resolved `config.yaml` therefore has the same `loop.*` keys in
pretrain-vpm, train-agm, train-vae and post-train. Stage-specific defaults (GRPO's lr 1e-6, the AGM's batch 16)
are given by the stage's `default_factory`, never by another key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch


@dataclass
class LoopConfig:
    """Optimisation and bookkeeping of one training stage (docs/design.md §11)."""

    # Optimizer steps (supervised stages) or GRPO iterations in total; a resumed run continues up to this.
    steps: int = 200
    # Samples per step and rank: windows (supervised stages), conditions B (GRPO; each rolled out G times).
    batch_size: int = 8
    # Micro-batches whose gradients are summed into one optimizer step (global batch = batch_size × grad_accum ×
    # ranks): how a small GPU reaches a large batch. GRPO splits each minibatch of conditions into this many.
    grad_accum: int = 1
    # "adamw" (torch), or "adamw8bit" (bitsandbytes: block-wise 8-bit moments, 6 bytes per parameter less; the
    # state of 1.5 B parameters drops from 12.2 to 3.0 GB).
    optimizer: Literal["adamw", "adamw8bit"] = "adamw"
    # AdamW: learning rate (paper: 1e-4 fine-tuning, 1e-6 post-training), decoupled weight decay, betas, eps.
    lr: float = 1e-4
    weight_decay: float = 0.0
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    # Linear lr warm-up over this many steps, then `lr_schedule`: "constant", or "cosine" towards 0 at `steps`.
    warmup_steps: int = 0
    lr_schedule: Literal["constant", "cosine"] = "constant"
    # Max global gradient norm (0 = no clipping; the norm is logged either way).
    grad_clip: float = 1.0
    # EMA of the trained weights, θ_ema ← β·θ_ema + (1 − β)·θ after every applied optimizer step, with diffusers'
    # warm-up β = min(ema_decay, (1 + t)/(10 + t)); 0 = off. Evaluations and the saved model use the EMA.
    ema_decay: float = 0.0
    # Autocast of the forward passes: "no", "bf16", or "fp16" (with a gradient scaler). Log-probs stay float32.
    mixed_precision: Literal["no", "bf16", "fp16"] = "no"
    # Recompute activations in the backward pass (diffusers' gradient checkpointing; SVD scale).
    gradient_checkpointing: bool = False
    # "auto" (CUDA when present), "cpu" or "cuda"; under torchrun each rank takes cuda:LOCAL_RANK.
    device: str = "auto"
    # torch CPU threads during the stage (0 = torch's default; 1 avoids oversubscription beside other jobs).
    threads: int = 0
    # Seeds the initialisation and the per-step generators (step t's randomness depends on (seed, rank, t) only).
    seed: int = 0
    # Steps between metrics.jsonl rows; between held-out evaluations (0 = only after the last step), and one
    # before the first step too with `eval_at_start`; between checkpoints (the last step always checkpoints).
    log_every: int = 10
    eval_every: int = 0
    eval_at_start: bool = False
    checkpoint_every: int = 100
    # Complete checkpoints kept in OUT/checkpoints/ (older ones are deleted once a newer one is in place).
    keep_checkpoints: int = 1
    # Also log to TensorBoard (OUT/tb/), and to Weights & Biases when installed ("online" or "offline").
    tensorboard: bool = True
    wandb: Literal["off", "online", "offline"] = "off"
    # A progress bar on the main process.
    progress: bool = True
    # Under torchrun: seconds any collective may wait (ranks wait while rank 0 alone writes a multi-GB checkpoint
    # or evaluates; torch's default of 10 minutes is too short at SVD scale).
    dist_timeout_s: float = 3600.0

    def validate(self, stage: str = "train") -> None:
        """Raise naming the `loop.*` key whose value cannot work, before any work starts."""

        def bad(key: str, why: str) -> ValueError:
            return ValueError(f"{stage} config key 'loop.{key}': {why}, got {getattr(self, key)!r}")

        for key in ("steps", "batch_size", "grad_accum", "log_every", "checkpoint_every", "keep_checkpoints"):
            if getattr(self, key) < 1:
                raise bad(key, "must be >= 1")
        for key in ("warmup_steps", "eval_every", "threads"):
            if getattr(self, key) < 0:
                raise bad(key, "must be >= 0")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise bad("lr", "must be a positive number")
        if not self.weight_decay >= 0:
            raise bad("weight_decay", "must be >= 0")
        if not all(0 <= b < 1 for b in self.adam_betas) or len(self.adam_betas) != 2:
            raise bad("adam_betas", "must be two numbers in [0, 1)")
        if not self.adam_eps > 0:
            raise bad("adam_eps", "must be positive")
        if not self.grad_clip >= 0:
            raise bad("grad_clip", "must be >= 0 (0 = no clipping)")
        if not 0.0 <= self.ema_decay < 1.0:
            raise bad("ema_decay", "must be in [0, 1) (0 = off)")
        if self.lr_schedule not in ("constant", "cosine"):
            raise bad("lr_schedule", "must be 'constant' or 'cosine'")
        if self.optimizer not in ("adamw", "adamw8bit"):
            raise bad("optimizer", "must be 'adamw' or 'adamw8bit'")
        if self.mixed_precision not in ("no", "bf16", "fp16"):
            raise bad("mixed_precision", "must be 'no', 'bf16' or 'fp16'")
        if self.wandb not in ("off", "online", "offline"):
            raise bad("wandb", "must be 'off', 'online' or 'offline'")
        if not self.dist_timeout_s > 0:
            raise bad("dist_timeout_s", "must be positive")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise bad("device", "must be 'auto', 'cpu', 'cuda' or 'cuda:N'")

    def resume_exempt(self) -> tuple[str, ...]:
        """`loop.*` keys a resumed run may change: bookkeeping, and `steps` unless the lr schedule depends on it."""
        keys = ["loop." + k for k in BOOKKEEPING]
        if self.lr_schedule == "constant":
            keys.append("loop.steps")
        return tuple(keys)


# Knobs that change what is logged or how fast, never what is trained: a resume or a demo re-run may change them.
BOOKKEEPING = ("log_every", "eval_every", "checkpoint_every", "keep_checkpoints", "tensorboard", "wandb",
               "progress", "threads", "dist_timeout_s")  # fmt: skip


def learning_rate(loop: LoopConfig, step: int) -> float:
    """The lr of (0-based) step `step`: linear warm-up over `warmup_steps`, then `lr_schedule`."""
    warm = min(1.0, (step + 1) / loop.warmup_steps) if loop.warmup_steps else 1.0
    if loop.lr_schedule == "constant":
        return loop.lr * warm
    if loop.lr_schedule == "cosine":
        w = min(loop.warmup_steps, loop.steps - 1)
        progress = max(0, step - w) / max(1, loop.steps - w)  # 0 after warm-up … → 1 at the last step
        return loop.lr * warm * 0.5 * (1 + math.cos(math.pi * progress))
    raise ValueError(f"loop.lr_schedule must be 'constant' or 'cosine', got {loop.lr_schedule!r}")


def resolve_device(name: str, local_rank: int = 0, distributed: bool = False) -> torch.device:
    """`loop.device` as a torch device: "auto" is CUDA when present; a torchrun rank takes cuda:LOCAL_RANK."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and distributed:
        return torch.device(f"cuda:{local_rank}")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"loop.device={name!r} but CUDA is not available on this machine (use auto or cpu)")
    if name != "cpu" and not name.startswith("cuda"):
        raise ValueError(f"loop.device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {name!r}")
    return torch.device(name)
