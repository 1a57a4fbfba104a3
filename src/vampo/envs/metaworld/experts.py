"""MetaWorld's scripted policies (`metaworld.policies.ENV_POLICY_MAP`) acting in our 7-D action space."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from vampo.envs.metaworld.actions import from_metaworld
from vampo.envs.metaworld.tasks import instruction


class MetaWorldExpert:
    """One scripted policy per task (they are stateless: the action is a function of MetaWorld's 39-D obs).

    `noise` adds N(0, noise²) to the MetaWorld xyz action before clipping, so demonstrations vary.
    """

    def __init__(self, noise: float = 0.0, rng: np.random.Generator | None = None):
        self.noise = float(noise)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self._policies: dict[str, Any] = {}

    def policy(self, task: str) -> Any:
        if task not in self._policies:
            instruction(task)
            from metaworld.policies import ENV_POLICY_MAP

            self._policies[task] = ENV_POLICY_MAP[task]()
        return self._policies[task]

    def act_metaworld(
        self, tasks: Sequence[str | None], mw_obs: np.ndarray, mask: np.ndarray | None = None
    ) -> np.ndarray:
        """MetaWorld 4-D actions (N, 4) in [−1, 1] for the envs in `mask` (other rows 0)."""
        n = len(tasks)
        out = np.zeros((n, 4), np.float32)
        idx = np.arange(n) if mask is None else np.flatnonzero(mask)
        with warnings.catch_warnings():
            # the policies warn whenever their P-gain response exceeds 1 (the env clips it; so do we)
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
            for i in idx:
                out[i] = self.policy(tasks[i]).get_action(np.asarray(mw_obs[i], dtype=np.float64))
        if self.noise > 0 and len(idx):
            out[idx, :3] += self.rng.normal(0.0, self.noise, (len(idx), 3)).astype(np.float32)
        return np.clip(out, -1.0, 1.0)

    def act(self, tasks: Sequence[str | None], mw_obs: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """Relative 7-D actions (N, 7) for the envs in `mask` (other rows 0)."""
        return from_metaworld(self.act_metaworld(tasks, mw_obs, mask))
