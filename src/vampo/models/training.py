"""The supervised training loop shared by the model stages (VAE, VPM pretraining, AGM training).

Resumable by construction: the randomness of step t (batch indices, σ, ε, dropout masks) comes from a
generator seeded with (seed, t), so a resumed run replays exactly the steps an uninterrupted run would take.
Checkpoints (safetensors) hold the trainable weights, the optimizer state, the global torch RNG state, the
step and, with `ema_decay`, the EMA of the trainable weights; they are written to a temporary folder and swapped
in, so a killed run never leaves a torn one. With an EMA, held-out evaluations and the model a stage saves use
the EMA weights (EDM and SVD train with one); the checkpoint keeps both, so a resumed run continues both.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from tqdm.auto import tqdm

from vampo.runlog import RunLog

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint"
EMA_WEIGHTS = "ema.safetensors"


@dataclass
class LoopConfig:
    """Optimisation and bookkeeping of one training stage."""

    steps: int = 200  # optimiser steps in total (a resumed run continues up to this)
    batch_size: int = 8  # windows per step
    lr: float = 1e-4  # AdamW learning rate (paper fine-tuning: 1e-4)
    weight_decay: float = 0.0  # AdamW decoupled weight decay
    warmup_steps: int = 0  # linear lr warm-up, then `lr_schedule`
    # After warm-up: "constant", or "cosine" from lr towards 0 at `steps` (diffusion policy's schedule).
    lr_schedule: str = "constant"
    grad_clip: float = 1.0  # max global grad norm (0 disables)
    log_every: int = 10  # steps between metrics.jsonl rows
    checkpoint_every: int = 100  # steps between checkpoints (the last step always checkpoints)
    seed: int = 0  # seeds init and the per-step generators
    device: str = "auto"  # "auto" (cuda if available), "cpu" or "cuda"
    tensorboard: bool = True  # also write TensorBoard event files
    mixed_precision: str = "no"  # "no" or "bf16" (autocast of the forward pass; GPU-scale presets)
    threads: int = 0  # torch CPU threads during the loop (0 = torch's default); 1 avoids oversubscription on busy CPUs
    # EMA of the trainable weights, θ_ema ← β·θ_ema + (1 − β)·θ after every step (0 = off; long diffusion runs use
    # 0.999–0.9999); β warms up as min(ema_decay, (1 + t)/(10 + t)), t = step − 1, diffusers' EMAModel default.
    ema_decay: float = 0.0


def ema_decay_at(loop: LoopConfig, step: int) -> float:
    """β of the EMA update after (1-based) optimiser step `step`: 0 at the first (a copy), then the warm-up."""
    t = step - 1
    return 0.0 if t <= 0 else min(loop.ema_decay, (1 + t) / (10 + t))


@torch.no_grad()
def ema_update(ema: list[Tensor], params: list[nn.Parameter], beta: float) -> None:
    """θ_ema ← β·θ_ema + (1 − β)·θ, in place: one fused call over all tensors (it runs after every step)."""
    if len(ema) != len(params):
        raise ValueError(f"{len(ema)} EMA tensors for {len(params)} trainable params")
    torch._foreach_lerp_(ema, [p.detach() for p in params], 1.0 - beta)


@torch.no_grad()
def swap_weights(ema: list[Tensor], params: list[nn.Parameter]) -> None:
    """Exchange the EMA and the live weights in place (twice restores both)."""
    for e, p in zip(ema, params, strict=True):
        tmp = p.detach().clone()
        p.copy_(e)
        e.copy_(tmp)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda', got {name!r}")
    return torch.device(name)


def step_generator(seed: int, step: int, device: torch.device | str = "cpu") -> torch.Generator:
    """The generator of step `step`: all randomness of that step, independent of how the run got there."""
    return torch.Generator(device=device).manual_seed(seed * 1_000_003 + step)


def sample_indices(n: int, batch: int, g: torch.Generator) -> list[int]:
    """`batch` indices drawn uniformly from [0, n) with g (i.i.d. minibatches)."""
    if n < 1:
        raise ValueError("the training dataset is empty")
    return torch.randint(n, (batch,), generator=g, device=g.device).tolist()


# ------------------------------------------------------------------------------------- checkpoint I/O


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, Tensor):
                tensors[f"{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def save_checkpoint(
    out: Path,
    step: int,
    module: nn.Module,
    opt: torch.optim.Optimizer,
    extra: dict | None = None,
    ema: dict[str, Tensor] | None = None,
):
    """out/checkpoint/{weights,optimizer,rng[,ema]}.safetensors + state.json, swapped in atomically."""
    tmp = out / (CHECKPOINT + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(
        {k: v.detach().cpu().contiguous().clone() for k, v in module.state_dict().items()},
        str(tmp / "weights.safetensors"),
    )
    opt_tensors, opt_meta = _optimizer_tensors(opt)
    save_file(opt_tensors, str(tmp / "optimizer.safetensors"))
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng.update({f"cuda{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
    save_file(rng, str(tmp / "rng.safetensors"))
    if ema is not None:
        save_file({k: v.detach().cpu().contiguous().clone() for k, v in ema.items()}, str(tmp / EMA_WEIGHTS))
    (tmp / "state.json").write_text(json.dumps({"step": step, "optimizer": opt_meta, **(extra or {})}, indent=1))
    final = out / CHECKPOINT
    old = out / (CHECKPOINT + ".old")
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    shutil.rmtree(old, ignore_errors=True)


def load_ema(out: Path, ema: dict[str, Tensor]) -> None:
    """Fill `ema` (name → tensor) from out/checkpoint/ema.safetensors; errors name the file and the keys."""
    path = out / CHECKPOINT / EMA_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(f"cannot resume with loop.ema_decay > 0: missing {path} (the run had no EMA)")
    stored = load_file(str(path))
    missing, extra = sorted(set(ema) - set(stored)), sorted(set(stored) - set(ema))
    if missing or extra:
        raise ValueError(f"{path}: EMA keys do not match the trained weights (missing {missing}, unexpected {extra})")
    for k, v in ema.items():
        if tuple(stored[k].shape) != tuple(v.shape):
            raise ValueError(f"{path}: {k} has shape {tuple(stored[k].shape)}, expected {tuple(v.shape)}")
        v.copy_(stored[k])


def load_checkpoint(out: Path, module: nn.Module, opt: torch.optim.Optimizer) -> int:
    """Restore weights, optimizer and RNG from out/checkpoint; returns the step it was taken at."""
    ck = out / CHECKPOINT
    for f in ("weights.safetensors", "optimizer.safetensors", "rng.safetensors", "state.json"):
        if not (ck / f).is_file():
            raise FileNotFoundError(f"cannot resume: missing {ck / f}")
    from vampo.models.checkpoint import load_checked

    device = next(module.parameters()).device
    load_checked(
        module, load_file(str(ck / "weights.safetensors"), device=str(device)), str(ck / "weights.safetensors")
    )
    state = json.loads((ck / "state.json").read_text())
    tensors = load_file(str(ck / "optimizer.safetensors"), device=str(device))
    per: dict[int, dict[str, Any]] = {}
    for key, v in list(tensors.items()) + list(state["optimizer"]["scalars"].items()):
        pid, name = key.split(".", 1)
        per.setdefault(int(pid), {})[name] = v
    for st in per.values():  # Adam keeps `step` on the CPU
        if isinstance(st.get("step"), Tensor):
            st["step"] = st["step"].cpu()
    opt.load_state_dict({"state": per, "param_groups": state["optimizer"]["param_groups"]})
    rng = load_file(str(ck / "rng.safetensors"))
    torch.set_rng_state(rng["torch"])
    if torch.cuda.is_available() and "cuda0" in rng:
        torch.cuda.set_rng_state_all([rng[f"cuda{i}"] for i in range(torch.cuda.device_count()) if f"cuda{i}" in rng])
    return int(state["step"])


# ------------------------------------------------------------------------------------------------ loop

StepFn = Callable[[int, torch.Generator], tuple[Tensor, dict[str, float], int]]


def train_loop(
    loop: LoopConfig,
    module: nn.Module,
    params: list[nn.Parameter],
    step_fn: StepFn,
    out: str | Path,
    run_cfg: Any,
    resume: bool = False,
    desc: str = "train",
    eval_fn: Callable[[int], dict[str, float]] | None = None,
    eval_every: int = 0,
) -> dict[str, float]:
    """Run `loop.steps` AdamW steps of `step_fn(step, generator) -> (loss, metrics, items)` on `params`.

    `module` is what checkpoints save/restore (its state dict). Returns the last logged metrics.
    """
    prev_threads = torch.get_num_threads()
    if loop.threads:
        torch.set_num_threads(loop.threads)
    try:
        return _train_loop(loop, module, params, step_fn, Path(out), run_cfg, resume, desc, eval_fn, eval_every)
    finally:
        torch.set_num_threads(prev_threads)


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


def check_run_folder(out: str | Path, resume: bool) -> None:
    """Refuse to start over a run folder that holds a checkpoint unless resuming (call it before slow setup)."""
    if not resume and (Path(out) / CHECKPOINT).exists():
        raise ValueError(f"{out} already holds a checkpoint; pass --resume to continue it or pick a new --out")


def _train_loop(loop, module, params, step_fn, out, run_cfg, resume, desc, eval_fn, eval_every) -> dict[str, float]:
    device = next(module.parameters()).device
    learning_rate(loop, 0)  # names a bad loop.lr_schedule before any work
    if loop.mixed_precision not in ("no", "bf16"):
        raise ValueError(f"loop.mixed_precision must be 'no' or 'bf16', got {loop.mixed_precision!r}")
    if not 0.0 <= loop.ema_decay < 1.0:
        raise ValueError(f"loop.ema_decay must be in [0, 1), got {loop.ema_decay}")
    opt = torch.optim.AdamW(params, lr=loop.lr, weight_decay=loop.weight_decay)
    ema: dict[str, Tensor] = {}  # name in `module`'s state dict → EMA, in the order of `params`; empty when off
    if loop.ema_decay > 0:
        ema = {n: p.detach().clone() for n, p in zip(_param_names(module, params), params, strict=True)}
    ema_tensors = list(ema.values())  # the same tensors (load_ema fills them in place), listed once for the hot loop
    start = 0
    if resume:
        if (out / CHECKPOINT).exists():
            start = load_checkpoint(out, module, opt)
            if ema:
                load_ema(out, ema)
            log.info("resumed %s from step %d", out, start)
        else:
            log.warning("--resume given but %s has no checkpoint; starting from step 0", out)
    check_run_folder(out, resume)
    runlog = RunLog(out, run_cfg, tensorboard=loop.tensorboard)
    runlog.truncate_after(start)
    last: dict[str, float] = {}
    t0, seen = time.perf_counter(), 0
    bar = tqdm(range(start, loop.steps), initial=start, total=loop.steps, desc=desc, dynamic_ncols=True)
    module.train()
    for step in bar:
        lr = learning_rate(loop, step)
        for group in opt.param_groups:
            group["lr"] = lr
        g = step_generator(loop.seed, step, device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=loop.mixed_precision == "bf16"):
            loss, metrics, items = step_fn(step, g)
        if not math.isfinite(float(loss.detach())):
            raise FloatingPointError(f"{desc}: loss is {float(loss.detach())} at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, loop.grad_clip if loop.grad_clip > 0 else float("inf"))
        opt.step()
        seen += items
        done = step + 1
        if ema:
            ema_update(ema_tensors, params, ema_decay_at(loop, done))
        if done % loop.log_every == 0 or done == loop.steps:
            dt = time.perf_counter() - t0
            last = {
                "loss": float(loss.detach()),
                "grad_norm": float(gnorm),
                "lr": lr,
                "items_per_s": seen / max(dt, 1e-9),
            }
            last.update(metrics)
            if eval_fn is not None and eval_every and (done % eval_every == 0 or done == loop.steps):
                module.eval()
                if ema:
                    swap_weights(ema_tensors, params)
                last.update(eval_fn(done))
                if ema:
                    swap_weights(ema_tensors, params)
                module.train()
            runlog.log(done, **last)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}", it_s=f"{seen / max(dt, 1e-9):.1f}")
        if done % loop.checkpoint_every == 0 or done == loop.steps:
            save_checkpoint(out, done, module, opt, ema=ema or None)
    module.eval()
    if ema:  # the stage saves what `module` holds: the EMA weights (the checkpoint keeps the live ones)
        swap_weights(ema_tensors, params)
    runlog.close()
    return last


def _param_names(module: nn.Module, params: list[nn.Parameter]) -> list[str]:
    """The state-dict names of `params` inside `module` (the EMA file's keys)."""
    names = {id(p): n for n, p in module.named_parameters()}
    missing = [i for i, p in enumerate(params) if id(p) not in names]
    if missing:
        raise ValueError(f"trainable params {missing} are not parameters of the checkpointed module")
    return [names[id(p)] for p in params]
