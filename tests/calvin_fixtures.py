"""A synthetic CALVIN-layout episode for tests that write splits (importable: tests/ is on sys.path via conftest)."""

from __future__ import annotations

import numpy as np


def fake_episode(t: int, rng: np.random.Generator, hw=(64, 64), ghw=(32, 32)) -> dict[str, np.ndarray]:
    """T frames of every `FRAME_SPEC` key: random images and depths, actions, robot and scene state."""
    return {
        "rgb_static": rng.integers(0, 255, (t, *hw, 3), dtype=np.uint8),
        "rgb_gripper": rng.integers(0, 255, (t, *ghw, 3), dtype=np.uint8),
        "depth_static": rng.random((t, *hw)).astype(np.float32),
        "depth_gripper": rng.random((t, *ghw)).astype(np.float32),
        "actions": rng.normal(size=(t, 7)),
        "rel_actions": rng.uniform(-1, 1, (t, 7)),
        "robot_obs": rng.normal(size=(t, 15)),
        "scene_obs": rng.normal(size=(t, 24)),
    }
