"""The training chassis: every stage (VAE, VPM pretraining, AGM training, GRPO post-training) runs in it.

A stage supplies only what is its own — a step function `step_fn(step, generator) -> metrics` that computes its
loss and calls `trainer.backward(loss)` and `trainer.optimizer_step(loss)` (once per optimizer step; GRPO calls
it once per minibatch), and optionally `eval_fn(step) -> metrics`. The chassis owns the rest, in this order:

    resume (newest complete checkpoint) → for each step: lr schedule → step_fn → log → evaluate → checkpoint
    → after the last step: the EMA weights into the module (what the stage saves)

and inside `optimizer_step`: gradient all-reduce across ranks → unscale (fp16) → clip → a non-finite loss or
gradient on any rank skips the update (logged, never applied) → AdamW step → EMA. A run in which every update
was skipped raises `NonFiniteTrainingError`. Step t's randomness comes from `generator(t)`, seeded by
(seed, rank, t) only, and the global RNG state is checkpointed, so a resumed run replays an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from vampo.train.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from vampo.train.config import LoopConfig, learning_rate
from vampo.train.distributed import (
    DistInfo,
    all_gather_cat,
    average_gradients,
    broadcast_parameters,
    param_sync_max_diff,
    reduce_float,
)
from vampo.train.ema import EMA, param_names
from vampo.train.run_folder import RunFolder

log = logging.getLogger(__name__)

StepFn = Callable[[int, torch.Generator], dict[str, Any]]
LossFn = Callable[[int, torch.Generator], tuple[Tensor, dict[str, float], int]]


class NonFiniteTrainingError(FloatingPointError):
    """Every optimizer step of a run had a non-finite loss or gradient: nothing was trained."""


class Stateful(Protocol):
    """Stage state that travels in the checkpoint beside the weights (e.g. DDPO's reward statistics)."""

    def checkpoint_state(self) -> dict[str, Any]: ...  # JSON-serialisable

    def load_checkpoint_state(self, state: dict[str, Any]) -> None: ...


def step_seed(seed: int, step: int, rank: int = 0) -> int:
    """The seed of step `step` on rank `rank` (63 bits; ranks never share a stream)."""
    return (seed * 1_000_003 + step + rank * 1_000_000_007) % (2**63 - 1)


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's CPU thread count set to `n` inside the context (0 leaves it), restored after."""
    prev = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(prev)


def enable_gradient_checkpointing(module: nn.Module) -> None:
    """diffusers' gradient checkpointing on the first (sub)module that offers it, and on the temporal transformer
    blocks diffusers leaves out (docs/design.md §11). Active in eval mode too: diffusers ≥ 0.32 checks
    `torch.is_grad_enabled()`, not `self.training`, so GRPO's update (dropout off) still recomputes."""
    from vampo.models.grad_checkpoint import checkpoint_temporal_blocks

    for m in module.modules():
        if hasattr(m, "enable_gradient_checkpointing"):
            m.enable_gradient_checkpointing()
            checkpoint_temporal_blocks(module)
            return
    raise ValueError("loop.gradient_checkpointing: the model has no enable_gradient_checkpointing()")


def sample_indices(n: int, batch: int, g: torch.Generator) -> list[int]:
    """`batch` indices drawn uniformly from [0, n) with g (i.i.d. minibatches)."""
    if n < 1:
        raise ValueError("the training dataset is empty")
    return torch.randint(n, (batch,), generator=g, device=g.device).tolist()


class Trainer:
    """AdamW on `params` of `module` (default: all its trainable parameters), with the loop of `loop`."""

    def __init__(self, loop: LoopConfig, module: nn.Module, params: Sequence[nn.Parameter] | None = None,
                 run: RunFolder | None = None, info: DistInfo | None = None, desc: str = "train"):  # fmt: skip
        loop.validate(desc)
        self.loop, self.module, self.run, self.desc = loop, module, run, desc
        self.info = info or DistInfo()
        self.params = [p for p in (module.parameters() if params is None else params) if p.requires_grad]
        if not self.params:
            raise ValueError(f"{desc}: the model has no trainable parameters")
        self.device = self.params[0].device
        if loop.gradient_checkpointing:
            enable_gradient_checkpointing(module)
        broadcast_parameters(module, self.info)  # every rank starts from rank 0's weights
        self.opt = build_optimizer(loop, self.params)
        fp16 = loop.mixed_precision == "fp16"
        self.scaler = torch.amp.GradScaler(self.device.type) if fp16 else None
        self.ema = EMA(param_names(module, self.params), self.params, loop.ema_decay) if loop.ema_decay > 0 else None
        self.step = 0  # steps done
        self.updates = 0  # optimizer steps applied
        self.skipped = 0  # optimizer steps skipped (non-finite loss or gradient)

    # ---- what a step function uses -------------------------------------------------------------------------------

    def generator(self, step: int) -> torch.Generator:
        """All randomness of step `step` on this rank, independent of how the run got there."""
        return torch.Generator(device=self.device).manual_seed(step_seed(self.loop.seed, step, self.info.rank))

    def autocast(self) -> contextlib.AbstractContextManager:
        """Autocast of `loop.mixed_precision` for the forward passes (a no-op for "no")."""
        dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.loop.mixed_precision)
        return torch.autocast(self.device.type, dtype=dtype) if dtype else contextlib.nullcontext()

    @property
    def lr(self) -> float:
        return float(self.opt.param_groups[0]["lr"])

    def backward(self, loss: Tensor) -> None:
        """loss.backward(), scaled under fp16; gradients add up until `optimizer_step`."""
        (self.scaler.scale(loss) if self.scaler is not None else loss).backward()

    def optimizer_step(self, loss: float) -> dict[str, float]:
        """Sync, clip and apply the accumulated gradients, or skip them when non-finite on any rank."""
        average_gradients(self.params, self.info)
        if self.scaler is not None:
            self.scaler.unscale_(self.opt)
        max_norm = self.loop.grad_clip if self.loop.grad_clip > 0 else float("inf")
        norm = float(torch.nn.utils.clip_grad_norm_(self.params, max_norm))
        bad = reduce_float(0.0 if math.isfinite(loss) and math.isfinite(norm) else 1.0, self.info, "max") > 0
        if bad:
            self.opt.zero_grad(set_to_none=True)
            self.skipped += 1
            if self.scaler is not None and math.isfinite(loss):  # fp16 overflow: the scaler halves its scale
                self.scaler.update()
                log.info("%s step %d: fp16 gradient overflow at scale %g; update skipped", self.desc, self.step,
                         self.scaler.get_scale())  # fmt: skip
            else:
                log.warning("%s step %d: non-finite loss or gradient (loss %s, grad norm %s); update skipped",
                            self.desc, self.step, loss, norm)  # fmt: skip
            return {"grad_norm": norm, "skipped": 1.0}
        if self.scaler is not None:
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        self.updates += 1
        if self.ema is not None:
            self.ema.update(self.updates)
        return {"grad_norm": norm, "skipped": 0.0}

    def supervised(self, loss_fn: LossFn) -> StepFn:
        """The step function of a supervised stage: `grad_accum` micro-batches of `loss_fn(step, g)`, one update."""

        def step_fn(step: int, g: torch.Generator) -> dict[str, Any]:
            total, metrics, items = 0.0, {}, 0
            for _ in range(self.loop.grad_accum):
                with self.autocast():
                    loss, metrics, n = loss_fn(step, g)
                value = float(loss.detach())
                total += value / self.loop.grad_accum
                items += n
                if math.isfinite(value):  # a non-finite micro-batch poisons the step: no backward, the update skips
                    self.backward(loss / self.loop.grad_accum)
            out = {"loss": total, **self.optimizer_step(total), **metrics, "items": items}
            if self.info.enabled:  # each rank's own loss: ranks that drew the same data and noise would agree
                out["rank_loss"] = all_gather_cat(torch.tensor([total], dtype=torch.float64), self.info).tolist()
            return out

        return step_fn

    @contextlib.contextmanager
    def ema_weights(self) -> Iterator[None]:
        """Context: the EMA weights in the module (a no-op without EMA)."""
        if self.ema is None:
            yield
        else:
            with self.ema.applied():
                yield

    # ---- the loop ------------------------------------------------------------------------------------------------

    def fit(self, step_fn: StepFn, eval_fn: Callable[[int], dict[str, Any]] | None = None, resume: bool = False,
            stateful: Stateful | None = None) -> dict[str, Any]:  # fmt: skip
        """Run steps up to `loop.steps` (from the newest checkpoint with `resume`); returns the last logged row."""
        loop, run = self.loop, self.run
        with torch_threads(loop.threads):
            if resume:
                self.restore(stateful)
            if run is not None:
                run.truncate_after(self.step)
            last: dict[str, Any] = {}
            if eval_fn is not None and loop.eval_at_start and self.step == 0:
                last = self._evaluate(eval_fn, 0)
                self._log(0, last)
            t0, seen, start = time.perf_counter(), 0, self.step
            show = loop.progress and self.info.is_main
            bar = tqdm(total=loop.steps, initial=start, desc=self.desc, disable=not show, dynamic_ncols=True)
            self.module.train()
            for step in range(start, loop.steps):
                lr = learning_rate(loop, step)
                for group in self.opt.param_groups:
                    group["lr"] = lr
                metrics = step_fn(step, self.generator(step))
                self.step = done = step + 1
                seen += int(metrics.pop("items", 0))
                row: dict[str, Any] = {}
                if done % loop.log_every == 0 or done == loop.steps:
                    row = {"lr": lr, "items_per_s": seen / max(time.perf_counter() - t0, 1e-9), **metrics}
                if eval_fn is not None and ((loop.eval_every and done % loop.eval_every == 0) or done == loop.steps):
                    row.update(self._evaluate(eval_fn, done))
                if row:
                    self._log(done, row)
                    last = row
                if done % loop.checkpoint_every == 0 or done == loop.steps:
                    self.save(stateful)
                bar.update(1)
                if "loss" in metrics:
                    bar.set_postfix(loss=f"{metrics['loss']:.4f}")
            bar.close()
        if self.step > start and self.updates == 0:
            ran = self.step - start
            raise NonFiniteTrainingError(f"{self.desc}: no update was applied in {ran} steps ({self.skipped} skipped "
                                         "for a non-finite loss or gradient, the rest for a non-finite reward); "
                                         "nothing was trained (lower loop.lr, or check the data)")
        if self.ema is not None:  # the stage saves what the module holds: the EMA (the checkpoint keeps both)
            self.ema.swap()
        self.module.eval()
        if self.info.enabled:  # the proof that the ranks trained one model
            diff = param_sync_max_diff(self.params, self.info)
            sync = {"world_size": self.info.world_size, "param_sync_max_diff": diff}
            self._log(self.step, sync)
            last = {**last, **sync}
        return last

    def _evaluate(self, eval_fn: Callable[[int], dict[str, Any]], step: int) -> dict[str, Any]:
        if not self.info.is_main:
            return {}
        self.module.eval()
        with torch.no_grad(), self.ema_weights():
            out = eval_fn(step)
        self.module.train()
        return out

    def _log(self, step: int, row: dict[str, Any]) -> None:
        if self.run is not None:
            self.run.log(step, **row)

    # ---- checkpoints ---------------------------------------------------------------------------------------------

    def save(self, stateful: Stateful | None = None) -> None:
        """One atomic checkpoint of everything a resume needs (rank 0 writes; other ranks wait for nothing)."""
        if not self.info.is_main or self.run is None:
            return
        opt_tensors, opt_meta = _optimizer_split(self.opt)
        rng = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available():
            rng.update({f"cuda{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
        tensors = {"model": self.module.state_dict(), "optimizer": opt_tensors, "rng": rng}
        if self.ema is not None:
            tensors["ema"] = self.ema.shadow
        state = {"updates": self.updates, "skipped": self.skipped, "optimizer": opt_meta,
                 "scaler": self.scaler.state_dict() if self.scaler is not None else None,
                 "stage": stateful.checkpoint_state() if stateful is not None else None}  # fmt: skip
        save_checkpoint(self.run.out, self.step, tensors, state, keep=self.loop.keep_checkpoints)

    def restore(self, stateful: Stateful | None = None) -> int:
        """Load the newest complete checkpoint of the run folder (if any) into every part; returns its step."""
        if self.run is None:
            raise ValueError(f"{self.desc}: resume needs a run folder")
        path = latest_checkpoint(self.run.out)
        if path is None:
            log.warning("%s: --resume but %s holds no checkpoint; starting from step 0", self.desc, self.run.out)
            return 0
        from vampo.models.checkpoint import load_checked

        tensors, state = load_checkpoint(path, device=str(self.device))
        load_checked(self.module, tensors["model"], str(path / "model.safetensors"))
        _optimizer_load(self.opt, tensors["optimizer"], state["optimizer"], str(path / "optimizer.safetensors"))
        if self.ema is not None:
            if "ema" not in tensors:
                raise ValueError(f"cannot resume with loop.ema_decay > 0: {path} has no ema.safetensors "
                                 "(the run had no EMA)")  # fmt: skip
            self.ema.load(tensors["ema"], str(path / "ema.safetensors"))
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        if stateful is not None and state.get("stage") is not None:
            stateful.load_checkpoint_state(state["stage"])
        rng = tensors["rng"]
        torch.set_rng_state(rng["torch"].cpu())
        if torch.cuda.is_available() and "cuda0" in rng:
            n = torch.cuda.device_count()
            torch.cuda.set_rng_state_all([rng[f"cuda{i}"].cpu() for i in range(n) if f"cuda{i}" in rng])
        self.step, self.updates, self.skipped = int(state["step"]), int(state["updates"]), int(state["skipped"])
        log.info("%s: resumed %s at step %d", self.desc, path, self.step)
        return self.step


def _flatten(prefix: str, st: dict[str, Any], tensors: dict[str, Tensor], scalars: dict[str, Any]) -> None:
    for k, v in st.items():
        key = f"{prefix}.{k}"
        if isinstance(v, dict):  # bitsandbytes nests its quantisation state one level down
            _flatten(key, v, tensors, scalars)
        elif isinstance(v, Tensor):
            tensors[key] = v
        else:
            scalars[key] = v


def _optimizer_split(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """An optimizer state dict as (tensors, JSON): safetensors for the moments, JSON for the rest (no pickle)."""
    sd = opt.state_dict()
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, Any] = {}
    for pid, st in sd["state"].items():
        _flatten(str(pid), st, tensors, scalars)
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _optimizer_load(opt: torch.optim.Optimizer, tensors: dict[str, Tensor], meta: dict[str, Any], source: str) -> None:
    per: dict[int, dict[str, Any]] = {}
    for key, v in list(tensors.items()) + list(meta["scalars"].items()):
        pid, *path = key.split(".")
        node = per.setdefault(int(pid), {})
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = v
    for st in per.values():  # Adam keeps `step` on the CPU
        if isinstance(st.get("step"), Tensor):
            st["step"] = st["step"].cpu()
    groups = meta["param_groups"]
    if sum(len(g["params"]) for g in groups) != sum(len(g["params"]) for g in opt.param_groups):
        raise ValueError(f"{source}: the optimizer state is for another set of trainable parameters")
    opt.load_state_dict({"state": per, "param_groups": groups})


def build_optimizer(loop: LoopConfig, params: Sequence[nn.Parameter]) -> torch.optim.Optimizer:
    """AdamW of `loop` (`loop.optimizer`: torch's, or bitsandbytes' 8-bit AdamW — moments in 2 bytes, not 8)."""
    kwargs = dict(lr=loop.lr, betas=tuple(loop.adam_betas), eps=loop.adam_eps, weight_decay=loop.weight_decay)
    if loop.optimizer == "adamw8bit":
        try:
            import bitsandbytes as bnb
        except ImportError as e:
            raise ValueError("loop.optimizer=adamw8bit needs bitsandbytes: pip install 'vampo[gpu]' "
                             "(or pip install bitsandbytes)") from e  # fmt: skip
        return bnb.optim.AdamW8bit(params, **kwargs)
    return torch.optim.AdamW(params, **kwargs)
