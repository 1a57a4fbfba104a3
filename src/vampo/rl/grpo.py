"""GRPO / DDPO post-training of a video denoiser as a step of the training chassis (paper Algorithm 1).

One step (an "iteration") on each rank: B conditions → roll out G members each with the group-shared first step
(rollout.py) → rewards against the expert latents x0 → advantages (group-normalised, or DDPO's per-condition
running statistics) → `ppo_epochs` passes of the clipped loss over `num_minibatches` minibatches of whole groups,
each one optimizer step of the chassis (`vampo.train.Trainer`: gradient sync, clip, non-finite skip, EMA).

Hygiene: log-probs in float32 under autocast; the first inner update is exactly on-policy (ratio 1: it evaluates
with the rollout's batch shapes); a non-finite reward skips the iteration, a non-finite loss or gradient the
update (logged, never applied). The rollout noise of iteration t on rank r comes from generators seeded by
(seed, r, t) (`rank_seed`), so ranks never draw the same groups (docs/design.md §7) and a resumed run replays an
uninterrupted one exactly.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor, nn

from vampo.diffusion import hybrid_sample, karras_sigmas
from vampo.rewards import get_reward, latent_consistency
from vampo.rl.advantages import PerConditionStatTracker, group_advantages, zero_std_fraction
from vampo.rl.losses import gaussian_mean_kl, grpo_loss, loss_stats
from vampo.rl.rollout import Rollout, chunked, expand_cond, initial_noise, resolve_stochastic_steps, rollout
from vampo.rl.update import evaluate_step, sample_index, step_mean
from vampo.train.distributed import DistInfo, all_gather_cat, rank_seed, reduce_float
from vampo.train.loop import Trainer

log = logging.getLogger(__name__)

CondFn = Callable[[dict[str, Tensor]], Any]


@dataclass
class GRPOConfig:
    """The algorithm's knobs (paper appendix Table S2 defaults where it gives them); optimisation is `loop.*`."""

    # grpo: group-normalised advantages (paper); ddpo: per-condition running statistics, no groups (ablation).
    algo: Literal["grpo", "ddpo"] = "grpo"
    # G, members per condition (paper: 8). B, conditions per rank and iteration, is `loop.batch_size`.
    group_size: int = 8
    # Sampling steps of the Karras schedule (VPP/reference: 20).
    num_steps: int = 20
    # SVD's sampling range (docs/design.md §4): σ_min 0.002, σ_max 700, ρ 7.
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
    # β of the KL penalty to the frozen initial policy (reference: 0, no KL term).
    kl_coef: float = 0.0
    # Clips per denoiser call in the rollout's deterministic ODE tail and in the held-out evaluation (0 = all at
    # once). Memory only: the stochastic steps keep the update's shapes (first ratio exactly 1) whatever it is.
    tail_chunk: int = 0
    # DDPO tracker: rewards kept per condition, and how many before its own statistics are used.
    ddpo_buffer_size: int = 32
    ddpo_min_count: int = 4

    def validate(self, batch_size: int, grad_accum: int = 1) -> None:
        """Raise naming the key that cannot work with B = `batch_size` conditions per rank."""

        def bad(key: str, why: str) -> ValueError:
            return ValueError(f"post-train config key {key!r}: {why}")

        if self.group_size < 1:
            raise bad("grpo.group_size", f"must be >= 1, got {self.group_size}")
        if self.algo == "grpo" and self.group_size < 2:
            raise bad("grpo.group_size", "GRPO needs groups of at least 2 (use algo: ddpo for G = 1)")
        if self.num_minibatches < 1 or batch_size % self.num_minibatches:
            raise bad("grpo.num_minibatches", f"{self.num_minibatches} must divide loop.batch_size {batch_size}")
        if (batch_size // self.num_minibatches) % grad_accum:
            raise bad("loop.grad_accum", f"{grad_accum} must divide the {batch_size // self.num_minibatches} "
                      "conditions of a minibatch (loop.batch_size / grpo.num_minibatches)")  # fmt: skip
        if self.ppo_epochs < 1:
            raise bad("grpo.ppo_epochs", f"must be >= 1, got {self.ppo_epochs}")
        if not 0 < self.clip_range < 1:
            raise bad("grpo.clip_range", f"must be in (0, 1), got {self.clip_range}")
        if self.kl_coef < 0:
            raise bad("grpo.kl_coef", f"must be >= 0, got {self.kl_coef}")
        if self.tail_chunk < 0:
            raise bad("grpo.tail_chunk", f"must be >= 0 (0 = all at once), got {self.tail_chunk}")
        if self.num_steps < 2:  # the step into σ = 0 is deterministic: one step would leave nothing to train
            raise bad("grpo.num_steps", f"must be >= 2, got {self.num_steps}")
        if not 0 < self.sigma_min < self.sigma_max:
            raise bad("grpo.sigma_min", f"need 0 < sigma_min < sigma_max, got {self.sigma_min}, {self.sigma_max}")
        if self.adv_clip is not None and not self.adv_clip > 0:
            raise bad("grpo.adv_clip", f"must be positive or null, got {self.adv_clip}")
        try:
            resolve_stochastic_steps(self.stochastic_steps, self.num_steps)
        except ValueError as e:
            raise bad("grpo.stochastic_steps", str(e)) from e
        try:
            get_reward(self.reward)
        except (KeyError, ValueError) as e:
            raise bad("grpo.reward", str(e.args[0] if e.args else e)) from e


@dataclass
class Batch:
    """A batch of B conditions as the GRPO step consumes it."""

    latents: Tensor  # (B, F, C, h, w) expert latents x0 (frame 0 is the conditioning frame)
    cond: Any  # denoiser cond with a leading B dim
    keys: list[int]  # condition ids (dataset indices), for DDPO's per-condition statistics


def collate(
    items: Sequence[dict[str, Any]], cond_fn: CondFn, device: torch.device | str, keys: Sequence[int] | None = None
) -> Batch:
    """Stack latent-cache items into a `Batch` (partial batches work); `cond_fn` builds the denoiser cond from
    {"latents": (B, F, C, h, w), "lang_emb": (B, D) and "lang": B strings, where the items have them}.

    `keys` are the condition ids (dataset indices); by default each item's `index`, else its position.
    """
    if not items:
        raise ValueError("cannot collate an empty batch")
    if "latents" not in items[0]:
        raise ValueError(f"dataset items need key 'latents' (docs/interfaces.md latent cache); got {sorted(items[0])}")
    batch: dict[str, Any] = {
        k: torch.stack([torch.as_tensor(it[k]) for it in items]).to(device)
        for k in ("latents", "lang_emb")
        if k in items[0]
    }
    if "lang" in items[0]:
        batch["lang"] = [str(it["lang"]) for it in items]
    if keys is None:
        keys = [int(it.get("index", i)) for i, it in enumerate(items)]
    return Batch(latents=batch["latents"].float(), cond=cond_fn(batch), keys=[int(k) for k in keys])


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
        return [int(self._epoch(pos // self.shard)[pos % self.shard]) for pos in range(start, start + self.batch_size)]


class GRPO:
    """The post-training step for `trainer` (whose module is the denoiser `policy`): `iteration(batch)`."""

    def __init__(self, policy: nn.Module, cfg: GRPOConfig, trainer: Trainer,
                 reward_kwargs: dict[str, Any] | None = None):  # fmt: skip
        cfg.validate(trainer.loop.batch_size, trainer.loop.grad_accum)
        self.policy, self.cfg, self.trainer = policy, cfg, trainer
        self.info, self.device = trainer.info, trainer.device
        self.ref = copy.deepcopy(policy).eval().requires_grad_(False) if cfg.kl_coef > 0 else None
        self.tracker = PerConditionStatTracker(cfg.ddpo_buffer_size, cfg.ddpo_min_count) if cfg.algo == "ddpo" else None
        self.sigmas = karras_sigmas(cfg.num_steps, cfg.sigma_min, cfg.sigma_max, cfg.rho, device=self.device)
        self.k = resolve_stochastic_steps(cfg.stochastic_steps, cfg.num_steps)
        self.reward_fn = get_reward(cfg.reward)
        self.reward_kwargs = {"l1_weight": cfg.l1_weight, "cos_weight": cfg.cos_weight, **(reward_kwargs or {})}
        self.callback = None  # optional StepInfo callback of the rollout (first-step feature capture)
        self.last_noise_sum = 0.0  # Σ x_{σ_0} of the last rollout (a cheap fingerprint of this rank's noise)

    @property
    def seed(self) -> int:
        return self.trainer.loop.seed

    def generator(self, step: int, stream: int = 0) -> torch.Generator:
        """The rollout noise of iteration `step` on this rank (stream 1 seeds the global RNG, e.g. dropout)."""
        return torch.Generator(self.device).manual_seed(rank_seed(self.seed, self.info.rank, 2 * step + stream))

    # ---- one iteration ---------------------------------------------------------------------------------------

    def do_rollout(self, batch: Batch, gen: torch.Generator) -> Rollout:
        cfg = self.cfg
        b = batch.latents.shape[0]
        x_init = initial_noise(tuple(batch.latents.shape), self.sigmas[0], gen, self.device)  # (B, F, C, h, w)
        self.last_noise_sum = float(x_init.double().sum())
        was_training = self.policy.training
        self.policy.eval()
        try:
            with self.trainer.autocast():
                return rollout(self.policy, x_init, self.sigmas, batch.cond, cfg.group_size, self.k, gen,
                               share_first_step=cfg.share_first_step, eta=cfg.eta, chunk=b // self._micro_batches,
                               callback=self.callback, tail_chunk=cfg.tail_chunk or None)  # fmt: skip
        finally:
            self.policy.train(was_training)

    @property
    def _micro_batches(self) -> int:
        """Denoiser calls per rollout step: one per micro-batch of the update, so its shapes match (ratio 1)."""
        return self.cfg.num_minibatches * self.trainer.loop.grad_accum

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
            with self.trainer.autocast():
                out[i] = step_mean(self.ref, x, ro.sigmas[i], ro.sigmas[i + 1], cond, ro.eta).float()
        return out

    def iteration(self, step: int, batch: Batch) -> dict[str, Any]:
        """Rollout → reward → advantages → clipped-loss updates; returns this iteration's (rank-reduced) metrics."""
        cfg, info = self.cfg, self.info
        gen = self.generator(step)
        torch.manual_seed(rank_seed(self.seed, info.rank, 2 * step + 1))  # e.g. dropout, per rank and step
        t0 = time.perf_counter()
        ro = self.do_rollout(batch, gen)
        t1 = time.perf_counter()
        rewards = self.rewards(ro, batch)
        skipped_reward = reduce_float(0.0 if bool(torch.isfinite(rewards).all()) else 1.0, info, "max") > 0
        all_r = all_gather_cat(rewards.contiguous(), info)
        metrics: dict[str, Any] = {"reward_mean": float(all_r.mean()), "reward_std": float(all_r.std(correction=0))}
        if cfg.group_size > 1:  # groups whose members all got the same reward carry no GRPO signal
            metrics["zero_std_frac"] = reduce_float(zero_std_fraction(rewards, cfg.group_size), info)
        if not skipped_reward:
            adv = self.advantages(rewards, batch)
        t2 = time.perf_counter()
        if skipped_reward:
            log.warning("step %d: non-finite reward on some rank; update skipped", step)
            metrics.update(skipped=1.0, skipped_reason="reward")
        else:
            metrics.update(self._optimise(ro, batch, adv))
        t3 = time.perf_counter()
        metrics.update(time_rollout=t1 - t0, time_reward=t2 - t1, time_opt=t3 - t2, items=ro.sample.shape[0])
        if info.enabled:  # which conditions and noise each rank drew: they must differ (docs/design.md §7)
            keys = torch.tensor(batch.keys, dtype=torch.int64, device=self.device)
            metrics["rank_keys"] = all_gather_cat(keys[None], info).tolist()
            noise = torch.tensor([self.last_noise_sum], dtype=torch.float64, device=self.device)
            metrics["rank_noise_sum"] = all_gather_cat(noise, info).tolist()
        return metrics

    def _optimise(self, ro: Rollout, batch: Batch, adv: Tensor) -> dict[str, float]:
        cfg, info, tr = self.cfg, self.info, self.trainer
        b, g = ro.num_conditions, ro.group_size
        steps = ro.trained_steps
        accum = tr.loop.grad_accum
        ref_means = self._ref_means(ro, batch) if self.ref is not None else {}
        minibatches = torch.arange(b, device=self.device).chunk(cfg.num_minibatches)
        new_lps, old_lps, losses, kls, norms = [], [], [], [], []
        first_ratio = float("nan")
        skipped = 0
        self.policy.eval()  # dropout off, as in the rollout: the recompute must evaluate the same function
        for epoch in range(cfg.ppo_epochs):
            for mb_i, minibatch in enumerate(minibatches):
                mb_loss = 0.0
                for micro in minibatch.chunk(accum):  # micro-batches of whole groups, one update per minibatch
                    rows = sample_index(micro, g)
                    for i in steps:
                        with tr.autocast():
                            ev = evaluate_step(self.policy, ro, i, batch.cond, micro)
                        old = ro.log_probs[rows, i]
                        loss = grpo_loss(ev.log_probs, old, adv[rows], cfg.clip_range)
                        if self.ref is not None:
                            ref = ref_means[i][micro] if ev.shared else ref_means[i][rows]
                            kl = gaussian_mean_kl(ev.mean, ref, ro.stds[i]).mean()
                            kls.append(float(kl.detach()))
                            loss = loss + cfg.kl_coef * kl
                        tr.backward(loss / (len(steps) * accum))
                        mb_loss += float(loss.detach()) / (len(steps) * accum)
                        new_lps.append(ev.log_probs.detach())
                        old_lps.append(old)
                        if epoch == 0 and mb_i == 0 and i == steps[0] and first_ratio != first_ratio:
                            first_ratio = float(torch.exp(ev.log_probs.detach() - old).sub(1).abs().max())
                upd = tr.optimizer_step(mb_loss)
                losses.append(mb_loss)
                norms.append(upd["grad_norm"])
                skipped += int(upd["skipped"])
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

    # ---- evaluation and checkpoint state ----------------------------------------------------------------------

    @torch.no_grad()
    def evaluate(self, batch: Batch, seed: int) -> dict[str, Any]:
        """Held-out latent L1 / cos of sampled predictions; same conditions and same noise (from `seed`) each call.

        The chassis calls it with the EMA weights in place. Returns means and the per-sample L1 (for paired tests).
        """
        gen = torch.Generator(self.device).manual_seed(seed)
        x_init = initial_noise(tuple(batch.latents.shape), self.sigmas[0], gen, self.device)
        was = self.policy.training
        self.policy.eval()
        with self.trainer.autocast():
            den = chunked(self.policy, self.cfg.tail_chunk or None)
            pred = hybrid_sample(den, x_init, self.sigmas, batch.cond, self.k, generator=gen).sample
        self.policy.train(was)
        pred = pred.float()
        l1 = (pred - batch.latents).abs().flatten(1).mean(dim=1)
        cos = latent_consistency(pred, batch.latents, l1_weight=0.0, cos_weight=1.0)
        return {"heldout_l1": float(l1.mean()), "heldout_cos": float(cos.mean()), "heldout_l1_per_sample": l1.tolist()}

    def checkpoint_state(self) -> dict[str, Any]:
        """DDPO's per-condition reward buffers (JSON), so that a resumed run normalises as an uninterrupted one."""
        return {"tracker": self.tracker.to_json() if self.tracker is not None else None}

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        if self.tracker is not None and state.get("tracker") is not None:
            self.tracker.load_json(state["tracker"])
