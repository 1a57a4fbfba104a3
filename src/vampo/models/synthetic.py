"""A synthetic dataset with the `CalvinWindows` item dict (docs/interfaces.md), for tests and benchmarks.

A coloured square moves across a grey table with a task-dependent velocity; the gripper view is a zoomed crop
around it; actions are the (scaled) velocity; `lang_emb` is a fixed unit vector per task. Deterministic in
(seed, index); no files. Use it where the real benchmark data is not needed (or not yet generated).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

TASKS = ("push_left", "push_right", "push_up", "push_down")
_VELOCITY = {"push_left": (-1, 0), "push_right": (1, 0), "push_up": (0, -1), "push_down": (0, 1)}


class SyntheticWindows(Dataset):
    """`n` windows of F frames: rgb_static (F, S, S, 3), rgb_gripper (F, S/2, S/2, 3), actions (K, 7), …"""

    def __init__(
        self,
        n: int = 32,
        num_frames: int = 8,
        action_chunk: int = 10,
        size: int = 64,
        lang_dim: int = 384,
        seed: int = 0,
    ):
        if n < 1:
            raise ValueError(f"synthetic dataset size must be >= 1, got {n}")
        self.n, self.f, self.k, self.size, self.seed = n, num_frames, action_chunk, size, seed
        g = np.random.default_rng(seed)
        emb = g.standard_normal((len(TASKS), lang_dim)).astype(np.float32)
        self.lang_emb = emb / np.linalg.norm(emb, axis=1, keepdims=True)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not 0 <= i < self.n:
            raise IndexError(i)
        g = np.random.default_rng((self.seed, i))
        t = int(g.integers(len(TASKS)))
        task = TASKS[t]
        s, half = self.size, self.size // 2
        side = max(4, s // 8)
        vel = np.array(_VELOCITY[task]) * max(1, s // 32)
        start = g.integers(s // 4, max(s // 4 + 1, s - side - s // 4), size=2)
        colour = g.integers(60, 255, size=3).astype(np.uint8)
        static = np.full((self.f, s, s, 3), 110, dtype=np.uint8)
        gripper = np.full((self.f, half, half, 3), 90, dtype=np.uint8)
        for j in range(self.f):
            x, y = np.clip(start + j * vel, 0, s - side)
            static[j, y : y + side, x : x + side] = colour
            crop = static[j, max(0, y - half // 2) : y + half // 2, max(0, x - half // 2) : x + half // 2]
            gripper[j, : crop.shape[0], : crop.shape[1]] = crop
        actions = np.zeros((self.k, 7), dtype=np.float32)
        actions[:, 0], actions[:, 1] = vel[0] / max(1, s // 32) * 0.5, vel[1] / max(1, s // 32) * 0.5
        actions[:, 6] = 1.0
        robot_obs = np.zeros(15, dtype=np.float32)
        robot_obs[:2] = start / s
        return {
            "rgb_static": torch.from_numpy(static),
            "rgb_gripper": torch.from_numpy(gripper),
            "actions": torch.from_numpy(actions),
            "robot_obs": torch.from_numpy(robot_obs),
            "lang_emb": torch.from_numpy(self.lang_emb[t]),
            "lang": task.replace("_", " ") + " the block",
            "task": task,
            "frame": i * self.f,
            "episode": i,
        }
