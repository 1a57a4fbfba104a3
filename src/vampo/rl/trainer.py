"""GRPO / DDPO post-training of a video denoiser (paper Algorithm 1) with the group-shared first step.

One iteration on each rank: draw B conditions → roll out G members each (rollout.py) → rewards against the
expert latents x0 → advantages (group-normalised, or DDPO's per-condition running statistics) → `ppo_epochs`
passes of the clipped loss over `num_minibatches` minibatches of whole groups, one optimizer step each.

Hygiene: log-probs in float32 under autocast; the first inner step is exactly on-policy (ratio 1, same batch
shapes as the rollout); a non-finite reward, loss or gradient skips the update (logged, never applied);
randomness of iteration t on rank r comes from generators seeded by (seed, r, t), so a resumed run replays an
uninterrupted one exactly.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor, nn

from vampo.diffusion import hybrid_sample, karras_sigmas
from vampo.rewards import get_reward, latent_consistency
from vampo.rl.advantages import PerConditionStatTracker, group_advantages, zero_std_fraction
from vampo.rl.distributed import (
    DistInfo,
    all_gather_cat,
    average_gradients,
    broadcast_parameters,
    rank_seed,
    reduce_float,
)
from vampo.rl.losses import gaussian_mean_kl, grpo_loss, loss_stats
from vampo.rl.rollout import Rollout, expand_cond, initial_noise, resolve_stochastic_steps, rollout
from vampo.rl.update import evaluate_step, sample_index, step_mean

log = logging.getLogger(__name__)

CondFn = Callable[[dict[str, Tensor]], Any]


@dataclass
class GRPOConfig:
    """Algorithm knobs of post-training (paper appendix Table S2 defaults where it gives them)."""

    # grpo: group-normalised advantages (paper); ddpo: per-condition running statistics, no groups (ablation).
    algo: Literal["grpo", "ddpo"] = "grpo"
    # G, members per condition (paper: 8).
    group_size: int = 8
    # B, conditions per rank per iteration (paper: 8).
    batch_size: int = 8
    # Sampling steps of the Karras schedule (VPP/reference: 20).
    num_steps: int = 20
    # SVD's sampling range (DESIGN.md §4): σ_min 0.002, σ_max 700, ρ 7.
    sigma_min: float = 0.002
    sigma_max: float = 700.0
    rho: float = 7.0
    # k stochastic (ancestral) steps: 1 = paper, 5 = the "5-step SDE" ablation, "all" = DDPO-style.
    stochastic_steps: int | Literal["all"] = 1
    # Ancestral noise scale η (1 = Euler-Ancestral as in the paper).
    eta: float = 1.0
    # One first-step forward per condition instead of per sample (same loss and gradients, G× cheaper).
    share_first_step: bool = True
    # PPO clip ε (paper: 0.2).
    clip_range: float = 0.2
    # Bound on |A| (reference code: 2.0); None = no clip.
    adv_clip: float | None = None
    # eps in A = (r − mean)/(std + eps).
    adv_eps: float = 1e-8
    # Registered reward name (vampo.rewards.REWARDS): latent | latent_per_frame | pixel | user-registered.
    reward: str = "latent"
    # λ_L1 and λ_cos of the latent-consistency reward (paper: 1, 1).
    l1_weight: float = 1.0
    cos_weight: float = 1.0
    # Passes over each rollout batch (1 = strictly on-policy).
    ppo_epochs: int = 1
    # Optimizer steps per epoch; minibatches hold whole groups (B must be divisible).
    num_minibatches: int = 1
    # AdamW (paper post-training lr: 1e-6 at SVD scale).
    lr: float = 1e-6
    weight_decay: float = 0.0
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    # Max global gradient norm; None = no clipping (the norm is still logged).
    grad_clip: float | None = 1.0
    # β of the KL penalty to the frozen initial policy (reference: 0, no KL term).
    kl_coef: float = 0.0
    # EMA of the weights used for held-out evaluation; None = off.
    ema_decay: float | None = None
    # Autocast for the denoiser forwards (log-prob math stays float32): none | bf16.
    autocast: Literal["none", "bf16"] = "none"
    # DDPO tracker: rewards kept per condition, and how many before its own statistics are used.
    ddpo_buffer_size: int = 32
    ddpo_min_count: int = 4
    # Ask the policy to checkpoint activations (SVD scale), if it supports it.
    gradient_checkpointing: bool = False
    # Base seed; rank r's iteration t uses generators seeded by (seed, r, t).
    seed: int = 0

    def validate(self) -> None:
        def bad(key: str, why: str) -> ValueError:
            return ValueError(f"post-train config key {key!r}: {why}")

        if self.group_size < 1:
            raise bad("grpo.group_size", f"must be >= 1, got {self.group_size}")
        if self.algo == "grpo" and self.group_size < 2:
            raise bad("grpo.group_size", "GRPO needs groups of at least 2 (use algo: ddpo for G = 1)")
        if self.batch_size < 1:
            raise bad("grpo.batch_size", f"must be >= 1, got {self.batch_size}")
        if self.num_minibatches < 1 or self.batch_size % self.num_minibatches:
            raise bad("grpo.num_minibatches", f"{self.num_minibatches} must divide batch_size {self.batch_size}")
        if self.ppo_epochs < 1:
            raise bad("grpo.ppo_epochs", f"must be >= 1, got {self.ppo_epochs}")
        if not 0 < self.clip_range < 1:
            raise bad("grpo.clip_range", f"must be in (0, 1), got {self.clip_range}")
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise bad("grpo.ema_decay", f"must be in (0, 1), got {self.ema_decay}")
        if self.kl_coef < 0:
            raise bad("grpo.kl_coef", f"must be >= 0, got {self.kl_coef}")
        try:
            resolve_stochastic_steps(self.stochastic_steps, self.num_steps)
        except ValueError as e:
            raise bad("grpo.stochastic_steps", str(e)) from e
        get_reward(self.reward)


@dataclass
class Batch:
    """A batch of B conditions as the trainer consumes it."""

    latents: Tensor  # (B, F, C, h, w) expert latents x0 (frame 0 is the conditioning frame)
    cond: Any  # denoiser cond with a leading B dim
    keys: list[int]  # condition ids (dataset indices), for DDPO's per-condition statistics


def collate(
    items: Sequence[dict[str, Any]], cond_fn: CondFn, device: torch.device | str, keys: Sequence[int] | None = None
) -> Batch:
    """Stack latent-cache items (`latents`, `lang_emb`) into a `Batch` (partial batches work).

    `keys` are the condition ids (dataset indices); by default each item's `index`, else its position.
    """
    if not items:
        raise ValueError("cannot collate an empty batch")
    for k in ("latents", "lang_emb"):
        if k not in items[0]:
            raise ValueError(f"dataset items need key {k!r} (docs/interfaces.md latent cache); got {sorted(items[0])}")
    tensors = {k: torch.stack([torch.as_tensor(it[k]) for it in items]).to(device) for k in ("latents", "lang_emb")}
    if keys is None:
        keys = [int(it.get("index", i)) for i, it in enumerate(items)]
    return Batch(latents=tensors["latents"].float(), cond=cond_fn(tensors), keys=[int(k) for k in keys])


class ConditionSampler:
    """Which dataset rows rank r uses at iteration t: per epoch a permutation shared by all ranks (seeded by
    (seed, epoch)), rank r takes every W-th entry from r, batches run through the shards. Stateless in t."""

    def __init__(self, n: int, batch_size: int, seed: int, info: DistInfo):
        self.n, self.batch_size, self.seed, self.info = n, batch_size, seed, info
        self.shard = n // info.world_size
        if self.shard < 1:
            raise ValueError(f"the dataset has {n} items, fewer than the {info.world_size} ranks")
        self._cache: dict[int, Tensor] = {}

    def _epoch(self, e: int) -> Tensor:
        if e not in self._cache:
            g = torch.Generator().manual_seed(rank_seed(self.seed, 0, 10_000 + e))
            perm = torch.randperm(self.n, generator=g)[: self.shard * self.info.world_size]
            self._cache = {e: perm[self.info.rank :: self.info.world_size]}
        return self._cache[e]

    def indices(self, step: int) -> list[int]:
        start = step * self.batch_size
        out = []
        for pos in range(start, start + self.batch_size):
            out.append(int(self._epoch(pos // self.shard)[pos % self.shard]))
        return out


def _autocast(kind: str, device: torch.device):
    if kind == "none":
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


class GRPOTrainer:
    """Holds the policy, optimizer, optional frozen reference and EMA; `iteration(batch)` does one GRPO step."""

    def __init__(
        self,
        policy: nn.Module,
        cfg: GRPOConfig,
        device: torch.device | str = "cpu",
        info: DistInfo | None = None,
        reward_kwargs: dict[str, Any] | None = None,
    ):
        cfg.validate()
        self.cfg, self.info = cfg, info or DistInfo()
        self.device = torch.device(device)
        self.policy = policy.to(self.device)
        if cfg.gradient_checkpointing:
            self._enable_checkpointing(policy)
        broadcast_parameters(self.policy, self.info)
        self.params = [p for p in self.policy.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError("the policy has no trainable parameters")
        self.opt = torch.optim.AdamW(
            self.params, lr=cfg.lr, betas=cfg.adam_betas, eps=cfg.adam_eps, weight_decay=cfg.weight_decay
        )
        self.ref = copy.deepcopy(self.policy).eval().requires_grad_(False) if cfg.kl_coef > 0 else None
        self.ema = [p.detach().clone() for p in self.params] if cfg.ema_decay is not None else None
        self.tracker = PerConditionStatTracker(cfg.ddpo_buffer_size, cfg.ddpo_min_count) if cfg.algo == "ddpo" else None
        self.sigmas = karras_sigmas(cfg.num_steps, cfg.sigma_min, cfg.sigma_max, cfg.rho, device=self.device)
        self.k = resolve_stochastic_steps(cfg.stochastic_steps, cfg.num_steps)
        self.reward_fn = get_reward(cfg.reward)
        self.reward_kwargs = {"l1_weight": cfg.l1_weight, "cos_weight": cfg.cos_weight, **(reward_kwargs or {})}
        self.step = 0  # iterations done
        self.callback = None  # optional StepInfo callback of the rollout (first-step feature capture)
        self.last_noise_sum = 0.0  # Σ x_{σ_0} of the last rollout (a cheap fingerprint of this rank's noise)

    @staticmethod
    def _enable_checkpointing(policy: nn.Module) -> None:
        for m in policy.modules():
            if hasattr(m, "enable_gradient_checkpointing") and m is not policy:
                m.enable_gradient_checkpointing()
                return
        if hasattr(policy, "enable_gradient_checkpointing"):
            policy.enable_gradient_checkpointing()
            return
        raise ValueError("grpo.gradient_checkpointing: the policy has no enable_gradient_checkpointing()")

    # ---- one iteration ---------------------------------------------------------------------------------------

    def generator(self, step: int, stream: int = 0) -> torch.Generator:
        return torch.Generator(self.device).manual_seed(rank_seed(self.cfg.seed, self.info.rank, 2 * step + stream))

    def do_rollout(self, batch: Batch, gen: torch.Generator) -> Rollout:
        cfg = self.cfg
        b = batch.latents.shape[0]
        x_init = initial_noise(tuple(batch.latents.shape), self.sigmas[0], gen, self.device)  # (B, F, C, h, w)
        self.last_noise_sum = float(x_init.double().sum())
        was_training = self.policy.training
        self.policy.eval()
        try:
            with _autocast(cfg.autocast, self.device):
                return rollout(
                    self.policy,
                    x_init,
                    self.sigmas,
                    batch.cond,
                    cfg.group_size,
                    self.k,
                    gen,
                    share_first_step=cfg.share_first_step,
                    eta=cfg.eta,
                    chunk=b // cfg.num_minibatches,
                    callback=self.callback,
                )
        finally:
            self.policy.train(was_training)

    def rewards(self, ro: Rollout, batch: Batch) -> Tensor:
        """Reward of each sample against its condition's expert latents → (N,) or (N, F), float32."""
        target = batch.latents.repeat_interleave(ro.group_size, dim=0)  # (N, F, C, h, w)
        r = self.reward_fn(ro.sample.float(), target, **self.reward_kwargs)
        if r.shape[0] != target.shape[0]:
            raise ValueError(
                f"reward {self.cfg.reward!r} returned shape {tuple(r.shape)} for {target.shape[0]} samples"
            )
        return r.float()

    def advantages(self, rewards: Tensor, batch: Batch) -> Tensor:
        cfg = self.cfg
        if cfg.algo == "grpo":
            return group_advantages(rewards, cfg.group_size, cfg.adv_eps, cfg.adv_clip)
        keys = torch.tensor(batch.keys, device=rewards.device).repeat_interleave(cfg.group_size)
        # The tracker sees every rank's rewards, so it is identical on all ranks (and in rank 0's checkpoint).
        all_keys = all_gather_cat(keys, self.info).tolist()
        all_r = all_gather_cat(rewards.contiguous(), self.info)
        adv = self.tracker.update(all_keys, all_r)
        n = rewards.shape[0]
        adv = adv[self.info.rank * n : (self.info.rank + 1) * n]
        return adv.clamp(-cfg.adv_clip, cfg.adv_clip) if cfg.adv_clip is not None else adv

    @torch.no_grad()
    def _ref_means(self, ro: Rollout, batch: Batch) -> dict[int, Tensor]:
        """μ_ref of each trained step, once per rollout; per condition (once per group) at a shared first step."""
        out = {}
        for i in ro.trained_steps:
            x = ro.xs[i]  # (B, ...) at a shared first step, else (N, ...)
            cond = batch.cond if x.shape[0] == ro.num_conditions else expand_cond(batch.cond, ro.group_size)
            with _autocast(self.cfg.autocast, self.device):
                out[i] = step_mean(self.ref, x, ro.sigmas[i], ro.sigmas[i + 1], cond, ro.eta).float()
        return out

    def iteration(self, batch: Batch) -> dict[str, float]:
        """Rollout → reward → advantages → clipped-loss updates; returns this iteration's (rank-reduced) metrics."""
        cfg, info = self.cfg, self.info
        gen = self.generator(self.step)
        torch.manual_seed(rank_seed(cfg.seed, info.rank, 2 * self.step + 1))  # e.g. dropout, per rank and step
        t0 = time.perf_counter()
        ro = self.do_rollout(batch, gen)
        t1 = time.perf_counter()
        rewards = self.rewards(ro, batch)
        skipped_reward = reduce_float(0.0 if bool(torch.isfinite(rewards).all()) else 1.0, info, "max") > 0
        all_r = all_gather_cat(rewards.contiguous(), info)
        metrics: dict[str, Any] = {
            "reward_mean": float(all_r.mean()),
            "reward_std": float(all_r.std(correction=0)),
        }
        if cfg.group_size > 1:  # groups whose members all got the same reward carry no GRPO signal
            metrics["zero_std_frac"] = reduce_float(zero_std_fraction(rewards, cfg.group_size), info)
        if not skipped_reward:
            adv = self.advantages(rewards, batch)
        t2 = time.perf_counter()
        if skipped_reward:
            log.warning("step %d: non-finite reward on some rank; update skipped", self.step)
            metrics.update(skipped=1.0, skipped_reason="reward")
        else:
            metrics.update(self._optimise(ro, batch, adv))
        t3 = time.perf_counter()
        metrics.update(time_rollout=t1 - t0, time_reward=t2 - t1, time_opt=t3 - t2, lr=self.opt.param_groups[0]["lr"])
        if info.enabled:  # which conditions and noise each rank drew: they must differ (DESIGN.md §7)
            keys = torch.tensor(batch.keys, dtype=torch.int64, device=self.device)
            metrics["rank_keys"] = all_gather_cat(keys[None], info).tolist()
            noise = torch.tensor([self.last_noise_sum], dtype=torch.float64, device=self.device)
            metrics["rank_noise_sum"] = all_gather_cat(noise, info).tolist()
        self.step += 1
        return metrics

    def _optimise(self, ro: Rollout, batch: Batch, adv: Tensor) -> dict[str, float]:
        cfg, info = self.cfg, self.info
        b, g = ro.num_conditions, ro.group_size
        steps = ro.trained_steps
        ref_means = self._ref_means(ro, batch) if self.ref is not None else {}
        minibatches = torch.arange(b, device=self.device).chunk(cfg.num_minibatches)
        new_lps, old_lps, losses, kls, norms = [], [], [], [], []
        first_ratio = float("nan")
        skipped = 0
        self.policy.eval()  # dropout off, as in the rollout: the recompute must evaluate the same function
        for epoch in range(cfg.ppo_epochs):
            for mb_i, conditions in enumerate(minibatches):
                rows = sample_index(conditions, g)
                self.opt.zero_grad(set_to_none=True)
                mb_loss = 0.0
                for i in steps:
                    with _autocast(cfg.autocast, self.device):
                        ev = evaluate_step(self.policy, ro, i, batch.cond, conditions)
                    old = ro.log_probs[rows, i]
                    loss = grpo_loss(ev.log_probs, old, adv[rows], cfg.clip_range)
                    if self.ref is not None:
                        ref = ref_means[i][conditions] if ev.shared else ref_means[i][rows]
                        kl = gaussian_mean_kl(ev.mean, ref, ro.stds[i]).mean()
                        kls.append(float(kl.detach()))
                        loss = loss + cfg.kl_coef * kl
                    (loss / len(steps)).backward()
                    mb_loss += float(loss.detach()) / len(steps)
                    new_lps.append(ev.log_probs.detach())
                    old_lps.append(old)
                    if epoch == 0 and mb_i == 0 and i == steps[0]:
                        first_ratio = float(torch.exp(ev.log_probs.detach() - old).sub(1).abs().max())
                average_gradients(self.params, info)
                max_norm = cfg.grad_clip if cfg.grad_clip is not None else float("inf")
                norm = float(torch.nn.utils.clip_grad_norm_(self.params, max_norm))
                bad = reduce_float(0.0 if math.isfinite(mb_loss) and math.isfinite(norm) else 1.0, info, "max")
                losses.append(mb_loss)
                norms.append(norm)
                if bad > 0:
                    skipped += 1
                    self.opt.zero_grad(set_to_none=True)
                    log.warning("step %d: non-finite loss or gradient; optimizer step skipped", self.step)
                    continue
                self.opt.step()
                self._ema_update()
        st = loss_stats(torch.cat(new_lps), torch.cat(old_lps), cfg.clip_range)
        out = {
            "loss": reduce_float(sum(losses) / len(losses), info),
            "ratio_mean": reduce_float(st.ratio_mean, info),
            "ratio_min": reduce_float(st.ratio_min, info, "min"),
            "ratio_max": reduce_float(st.ratio_max, info, "max"),
            "clip_frac": reduce_float(st.clip_frac, info),
            "approx_kl": reduce_float(st.approx_kl, info),
            "first_ratio_dev": reduce_float(first_ratio, info, "max"),
            "grad_norm": sum(norms) / len(norms),
            "skipped": float(skipped),
        }
        if kls:
            out["kl_ref"] = reduce_float(sum(kls) / len(kls), info)
        return out

    def _ema_update(self) -> None:
        if self.ema is None:
            return
        d = self.cfg.ema_decay
        with torch.no_grad():
            for e, p in zip(self.ema, self.params, strict=True):
                e.lerp_(p.detach(), 1 - d)

    # ---- evaluation ------------------------------------------------------------------------------------------

    @torch.no_grad()
    def evaluate(self, batch: Batch, seed: int) -> dict[str, Any]:
        """Held-out latent L1 / cos of sampled predictions; same conditions and same noise (from `seed`) each call.

        Uses the EMA weights when enabled. Returns means and the per-sample L1 (for paired before/after tests).
        """
        gen = torch.Generator(self.device).manual_seed(seed)
        x_init = initial_noise(tuple(batch.latents.shape), self.sigmas[0], gen, self.device)
        with self.ema_weights():
            was = self.policy.training
            self.policy.eval()
            with _autocast(self.cfg.autocast, self.device):
                pred = hybrid_sample(self.policy, x_init, self.sigmas, batch.cond, self.k, generator=gen).sample
            self.policy.train(was)
        pred = pred.float()
        l1 = (pred - batch.latents).abs().flatten(1).mean(dim=1)
        cos = latent_consistency(pred, batch.latents, l1_weight=0.0, cos_weight=1.0)
        return {"heldout_l1": float(l1.mean()), "heldout_cos": float(cos.mean()), "heldout_l1_per_sample": l1.tolist()}

    @contextmanager
    def ema_weights(self) -> Iterator[None]:
        """Context: the EMA weights swapped into the policy (a no-op without EMA)."""
        if self.ema is None:
            yield
            return
        saved = [p.detach().clone() for p in self.params]
        with torch.no_grad():
            for p, e in zip(self.params, self.ema, strict=True):
                p.copy_(e)
        try:
            yield
        finally:
            with torch.no_grad():
                for p, s in zip(self.params, saved, strict=True):
                    p.copy_(s)

    # ---- checkpoints -----------------------------------------------------------------------------------------

    def save_checkpoint(self, path: str | Path) -> None:
        """`path/` ← policy.safetensors, ema.safetensors (if any), trainer.pt (optimizer, tracker, RNG, step)."""
        from safetensors.torch import save_file

        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.mkdir(parents=True, exist_ok=True)
        save_file(
            {k: v.detach().contiguous().cpu() for k, v in self.policy.state_dict().items()}, tmp / "policy.safetensors"
        )
        if self.ema is not None:
            save_file({f"p{i}": e.contiguous().cpu() for i, e in enumerate(self.ema)}, tmp / "ema.safetensors")
        state = {
            "step": self.step,
            "optimizer": self.opt.state_dict(),
            "tracker": self.tracker.state_dict() if self.tracker is not None else None,
            "torch_rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
        }
        torch.save(state, tmp / "trainer.pt")
        for f in tmp.iterdir():  # replace file by file so a killed save never leaves a mixed checkpoint
            f.replace(path / f.name)
        tmp.rmdir()

    def load_checkpoint(self, path: str | Path) -> None:
        from safetensors.torch import load_file

        path = Path(path)
        for name in ("policy.safetensors", "trainer.pt"):
            if not (path / name).is_file():
                raise FileNotFoundError(f"checkpoint {path} has no {name}")
        self.policy.load_state_dict(load_file(path / "policy.safetensors", device=str(self.device)))
        state = torch.load(path / "trainer.pt", map_location=self.device, weights_only=False)
        self.opt.load_state_dict(state["optimizer"])
        if self.ema is not None:
            ema_file = path / "ema.safetensors"
            if not ema_file.is_file():
                raise FileNotFoundError(f"checkpoint {path} has no ema.safetensors but grpo.ema_decay is set")
            loaded = load_file(ema_file, device=str(self.device))
            self.ema = [loaded[f"p{i}"] for i in range(len(self.params))]
        if self.tracker is not None and state["tracker"] is not None:
            self.tracker.load_state_dict(state["tracker"])
        torch.set_rng_state(state["torch_rng"].cpu())
        if state.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda_rng"]])
        self.step = int(state["step"])


@dataclass
class FitConfig:
    """The run loop around `GRPOTrainer.iteration`."""

    steps: int = 100  # iterations (each: B conditions × G members per rank)
    eval_every: int = 10  # held-out latent L1 every N iterations (and before the first, and after the last)
    eval_seed: int = 1234  # the held-out noise: the same every evaluation
    checkpoint_every: int = 50  # iterations between checkpoints (and one at the end)
    progress: bool = True  # tqdm bar on rank 0


def fit(
    trainer: GRPOTrainer,
    dataset: Any,
    cond_fn: CondFn,
    fc: FitConfig,
    out: str | Path | None = None,
    heldout: Batch | None = None,
    resume: bool = False,
    runlog: Any = None,
) -> list[dict[str, Any]]:
    """Run `fc.steps` iterations from the trainer's current step; checkpoints in `out/checkpoint` (rank 0).

    With `resume`, continues from `out/checkpoint` (policy, optimizer, EMA, tracker, RNG, step) and replays
    the remaining iterations exactly. Returns this process's metric rows (held-out rows included).
    """
    from tqdm import tqdm

    info = trainer.info
    ckpt = Path(out) / "checkpoint" if out is not None else None
    if resume:
        if ckpt is None or not (ckpt / "trainer.pt").is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt}")
        trainer.load_checkpoint(ckpt)
        log.info("resumed from %s at step %d", ckpt, trainer.step)
        if runlog is not None:
            runlog.truncate_after(trainer.step)
    sampler = ConditionSampler(len(dataset), trainer.cfg.batch_size, trainer.cfg.seed, info)
    rows: list[dict[str, Any]] = []

    def emit(row: dict[str, Any]) -> None:
        rows.append(row)
        if runlog is not None and info.is_main:
            runlog.log(**row)

    def held_out() -> None:
        if heldout is not None and info.is_main:
            emit({"step": trainer.step, **trainer.evaluate(heldout, fc.eval_seed)})

    if trainer.step == 0:
        held_out()
    bar = tqdm(total=fc.steps, initial=trainer.step, disable=not (fc.progress and info.is_main), desc="post-train")
    while trainer.step < fc.steps:
        indices = sampler.indices(trainer.step)
        batch = collate([dataset[i] for i in indices], cond_fn, trainer.device, keys=indices)
        metrics = trainer.iteration(batch)
        emit({"step": trainer.step, **metrics})
        bar.update(1)
        bar.set_postfix(reward=f"{metrics['reward_mean']:.4f}")
        if trainer.step % fc.eval_every == 0 or trainer.step == fc.steps:
            held_out()
        if ckpt is not None and info.is_main and (trainer.step % fc.checkpoint_every == 0 or trainer.step == fc.steps):
            trainer.save_checkpoint(ckpt)
    bar.close()
    return rows
