"""The environment protocol shared by every benchmark (docs/interfaces.md).

Observation (one env): `rgb_static` uint8 (H, W, 3), `rgb_gripper` uint8 (h, w, 3), `robot_obs` float32 (15,),
`scene_obs` float32 (24,); vectorised envs return the same keys with a leading env dim N.
Action: float32 (7,) CALVIN relative action in [-1, 1]: Δposition · 50, Δeuler · 20, gripper ±1 (−1 close).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, TypedDict, runtime_checkable

import numpy as np

ACTION_DIM = 7
ROBOT_OBS_DIM = 15
SCENE_OBS_DIM = 24
POS_SCALE = 50.0  # rel action = Δposition (m) · 50, clipped to [-1, 1]
ORN_SCALE = 20.0  # rel action = Δeuler (rad) · 20, clipped to [-1, 1]
GRIPPER_OPEN, GRIPPER_CLOSE = 1.0, -1.0
OBS_KEYS = ("rgb_static", "rgb_gripper", "robot_obs", "scene_obs")


class Observation(TypedDict):
    rgb_static: np.ndarray  # uint8 (H, W, 3) or (N, H, W, 3)
    rgb_gripper: np.ndarray  # uint8 (h, w, 3) or (N, h, w, 3)
    robot_obs: np.ndarray  # float32 (15,) or (N, 15)
    scene_obs: np.ndarray  # float32 (24,) or (N, 24)


def clip_action(action: np.ndarray) -> np.ndarray:
    """CALVIN's clipping: motion to [-1, 1], gripper to ±1 (> 0 opens)."""
    a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
    a[..., 6] = np.where(a[..., 6] > 0, GRIPPER_OPEN, GRIPPER_CLOSE)
    return a


def rel_action(delta_pos: np.ndarray, delta_euler: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """The relative action for a desired Δpos (m), Δeuler (rad) and gripper command (…, 7)."""
    a = np.concatenate(
        [np.asarray(delta_pos) * POS_SCALE, np.asarray(delta_euler) * ORN_SCALE, np.asarray(gripper)[..., None]], -1
    )
    return clip_action(a)


@runtime_checkable
class Oracle(Protocol):
    def tasks_completed(
        self, start_state: Mapping[str, np.ndarray], end_state: Mapping[str, np.ndarray]
    ) -> set[str]: ...


@runtime_checkable
class VecEnv(Protocol):
    """N envs stepped in one call; no auto-reset (the caller decides when a chain or subtask ends)."""

    num_envs: int

    def reset(self, seed: int | None = None, **kwargs: Any) -> Observation: ...

    def step(self, actions: np.ndarray) -> Observation: ...

    def get_state(self) -> dict[str, np.ndarray]: ...

    def set_state(self, state: Mapping[str, np.ndarray], indices: Sequence[int] | None = None) -> Observation: ...
