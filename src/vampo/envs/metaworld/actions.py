"""Our 7-D CALVIN-style relative action ↔ MetaWorld's 4-D action (no MuJoCo needed).

Ours: (Δx, Δy, Δz)·50 (m), (Δroll, Δpitch, Δyaw)·20 (rad), gripper (+1 open, −1 close), each in [−1, 1].
MetaWorld: xyz in [−1, 1], moving the mocap target by xyz · `action_scale` (1/100 m) per step, and a gripper
effort in [−1, 1] (+1 closes at full force, −1 opens).

- Position, metric-consistent: Δpos = a_ours / 50 = a_mw / 100, so a_mw = 2 · a_ours (clipped to [−1, 1]) and
  a_ours = a_mw / 2. MetaWorld's full step (1 cm) is 0.5 in our units; |a_ours| > 0.5 saturates.
- Orientation: MetaWorld fixes the hand orientation; the euler entries are ignored and recorded as 0.
- Gripper: effort = −a_ours[6]. ±1 keep CALVIN's meaning (open / close at full force); values in between are
  partial grips, which the scripted experts use (efforts 0.1–0.9): snapping them to ±1 drops expert success over
  MT50 from 0.98 to 0.88 (docs/metaworld.md), so they are kept as they are.
"""

from __future__ import annotations

import numpy as np

from vampo.envs.protocol import ACTION_DIM, POS_SCALE

MW_ACTION_DIM = 4
MW_ACTION_SCALE = 1.0 / 100  # metres of mocap motion per unit of MetaWorld action (SawyerXYZEnv.action_scale)
POS_GAIN = 1.0 / (POS_SCALE * MW_ACTION_SCALE)  # a_mw = POS_GAIN · a_ours (= 2)


def to_metaworld(action: np.ndarray) -> np.ndarray:
    """(…, 7) relative actions → (…, 4) MetaWorld actions (xyz, gripper effort), float32 in [−1, 1]."""
    a = np.asarray(action, dtype=np.float32)
    if a.shape[-1] != ACTION_DIM:
        raise ValueError(f"actions must have 7 entries in the last dim, got shape {a.shape}")
    out = np.empty((*a.shape[:-1], MW_ACTION_DIM), np.float32)
    out[..., :3] = np.clip(a[..., :3] * POS_GAIN, -1.0, 1.0)
    out[..., 3] = -np.clip(a[..., 6], -1.0, 1.0)
    return out


def from_metaworld(action: np.ndarray) -> np.ndarray:
    """(…, 4) MetaWorld actions → (…, 7) relative actions (euler 0); MetaWorld's own clipping is applied first."""
    a = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
    if a.shape[-1] != MW_ACTION_DIM:
        raise ValueError(f"MetaWorld actions must have 4 entries in the last dim, got shape {a.shape}")
    out = np.zeros((*a.shape[:-1], ACTION_DIM), np.float32)
    out[..., :3] = a[..., :3] / POS_GAIN
    out[..., 6] = -a[..., 3]
    return out


def absolute_actions(robot_obs: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """CALVIN's absolute action for a relative one: target tcp position, target euler (0), gripper, (…, 7)."""
    rel = np.asarray(rel, dtype=np.float64)
    out = np.zeros(rel.shape, np.float64)
    out[..., :3] = np.asarray(robot_obs)[..., :3] + rel[..., :3] / POS_SCALE
    out[..., 6] = rel[..., 6]
    return out
