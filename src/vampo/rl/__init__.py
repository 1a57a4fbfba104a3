"""GRPO post-training of the VPM: advantages, clipped losses, group-shared rollout, the trainer."""

from vampo.rl.advantages import PerConditionStatTracker, group_advantages, group_std, zero_std_fraction
from vampo.rl.losses import LossStats, clipped_terms, gaussian_mean_kl, grpo_loss, loss_stats
from vampo.rl.rollout import Rollout, expand_cond, rollout

__all__ = [
    "LossStats",
    "PerConditionStatTracker",
    "Rollout",
    "clipped_terms",
    "expand_cond",
    "gaussian_mean_kl",
    "group_advantages",
    "group_std",
    "grpo_loss",
    "loss_stats",
    "rollout",
    "zero_std_fraction",
]
