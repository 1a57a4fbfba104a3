"""`MetaWorldVecEnv`: N MetaWorld v3 envs (one task each) behind the environment protocol, stepped in lockstep.

Observation per env (docs/interfaces.md):
- `rgb_static` uint8 (H, H, 3): the `corner` camera, rotated upright (see `render.py`); H = image_size.
- `rgb_gripper` uint8 (h, h, 3): the wrist camera `gripperPOV` (mounted on the hand, looking at the fingers).
- `depth_static`, `depth_gripper` float32 (metres), with `depth=True`.
- `robot_obs` float32 (15,): tcp position (3, the fingertip centre), euler (3, zeros: MetaWorld fixes the hand
  orientation), gripper opening (1, finger distance in m = MetaWorld's normalised obs[3] · 0.1), arm joint angles
  (7, `right_j0..6` from qpos: MuJoCo has them, so they are filled rather than zeroed), last gripper action (1).
- `scene_obs` float32 (24,): MetaWorld's object block obs[4:18] (up to two objects × (position 3, quaternion 4),
  zero-padded by MetaWorld), the goal position obs[36:39] (3), then 7 zeros.
Actions are (N, 7) relative actions (`actions.py` maps them to MetaWorld's 4-D action). After every step
`success` (N,) holds the task's own `info["success"]` (the oracle). No auto-reset: the caller resets.

Episode seeding: `reset(seeds=...)` seeds each env (`env.seed(s)`) and draws the object and goal layout from
that env's own generator (`seeded_rand_vec`), so an episode depends on its seed only, not on batching.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vampo.envs import protocol
from vampo.envs.metaworld.actions import to_metaworld
from vampo.envs.metaworld.render import ModelRenderer, camera_is_upside_down
from vampo.envs.metaworld.tasks import instruction

log = logging.getLogger(__name__)

GRIPPER_NORM_M = 0.1  # MetaWorld divides the finger distance by 0.1 m (SawyerXYZEnv._get_curr_obs_combined_no_goal)
ARM_JOINTS = tuple(f"right_j{k}" for k in range(7))
MW_OBS_DIM = 39  # hand 3, gripper 1, objects 14, the same 18 of the previous step, goal 3
OBJ, GOAL = slice(4, 18), slice(36, 39)


def make_raw_env(task: str, max_path_length: int = 500) -> Any:
    """One goal-observable MetaWorld env whose layout is re-drawn from its own seeded generator at every reset."""
    instruction(task)  # validates the name
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gymnasium's passive checks on MetaWorld's Box bounds
        env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-goal-observable"](seed=0)
    env._freeze_rand_vec = False  # new object/goal positions at each reset (MetaWorld's _make_tasks does the same)
    env.seeded_rand_vec = True  # ... drawn from env.np_random (set by env.seed), not numpy's global generator
    env.max_path_length = int(max_path_length)
    return env


@dataclass
class _Slot:
    task: str
    env: Any
    joint_adr: np.ndarray
    renderer: ModelRenderer | None = None
    upright: dict[str, bool] = field(default_factory=dict)


class MetaWorldVecEnv:
    """N MetaWorld envs, one task per env; `step` steps the envs in `mask` (all by default) with 7-D actions."""

    def __init__(
        self,
        tasks: Sequence[str],
        image_size: int = 64,
        gripper_size: int = 32,
        depth: bool = False,
        images: bool = True,
        static_camera: str = "corner",
        gripper_camera: str = "gripperPOV",
        max_path_length: int = 500,
    ):
        tasks = list(tasks)
        if not tasks:
            raise ValueError("MetaWorldVecEnv needs at least one task")
        self.num_envs = len(tasks)
        self.image_size, self.gripper_size = int(image_size), int(gripper_size)
        self.depth = depth
        self.images = images  # False: observations hold robot_obs / scene_obs only (fast, for scripted policies)
        self.cameras = {"static": static_camera, "gripper": gripper_camera}
        self.max_path_length = int(max_path_length)
        self._pool: dict[str, list[_Slot]] = {}
        self.slots = [self._new_slot(t) for t in tasks]
        n = self.num_envs
        self.success = np.zeros(n, bool)
        self.infos: list[dict[str, Any]] = [{} for _ in range(n)]
        self._mw_obs = np.zeros((n, MW_OBS_DIM))
        self._grip = np.full(n, protocol.GRIPPER_OPEN)
        self._robot = np.zeros((n, protocol.ROBOT_OBS_DIM))
        self._scene = np.zeros((n, protocol.SCENE_OBS_DIM))
        self._img: dict[str, np.ndarray] = {}
        if images:
            self._img["rgb_static"] = np.zeros((n, self.image_size, self.image_size, 3), np.uint8)
            self._img["rgb_gripper"] = np.zeros((n, self.gripper_size, self.gripper_size, 3), np.uint8)
            if depth:
                self._img["depth_static"] = np.zeros((n, self.image_size, self.image_size), np.float32)
                self._img["depth_gripper"] = np.zeros((n, self.gripper_size, self.gripper_size), np.float32)

    # ------------------------------------------------------------------------------------------ envs
    def _new_slot(self, task: str) -> _Slot:
        free = self._pool.get(task)
        if free:
            return free.pop()
        env = make_raw_env(task, self.max_path_length)
        adr = np.array([env.model.joint(j).qposadr[0] for j in ARM_JOINTS])
        return _Slot(task, env, adr)

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(s.task for s in self.slots)

    def _renderer(self, slot: _Slot) -> ModelRenderer:
        if slot.renderer is None:
            slot.renderer = ModelRenderer(slot.env.model, max(self.image_size, self.gripper_size))
            slot.upright = {c: camera_is_upside_down(slot.env.model, slot.env.data, c) for c in self.cameras.values()}
        return slot.renderer

    # ----------------------------------------------------------------------------------- protocol
    def reset(
        self,
        seed: int | None = None,
        seeds: Sequence[int] | None = None,
        tasks: Sequence[str] | None = None,
        indices: Sequence[int] | None = None,
    ) -> dict[str, np.ndarray]:
        """Reset the envs in `indices` (all by default), optionally switching them to `tasks`, with one seed each
        (`seeds`, or drawn from `seed`). Returns the observation batch (other envs keep theirs)."""
        idx = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=int).reshape(-1)
        if seeds is None:
            seeds = np.random.SeedSequence(seed).generate_state(len(idx)).tolist()
        if len(seeds) != len(idx) or (tasks is not None and len(tasks) != len(idx)):
            raise ValueError(f"reset: {len(idx)} envs but {len(seeds)} seeds / {len(tasks or idx)} tasks")
        for j, i in enumerate(idx):
            if tasks is not None and tasks[j] != self.slots[i].task:
                old = self.slots[i]
                self._pool.setdefault(old.task, []).append(old)
                self.slots[i] = self._new_slot(tasks[j])
            env = self.slots[i].env
            env.seed(int(seeds[j]))
            obs, _ = env.reset()
            self._mw_obs[i] = obs
        self.success[idx] = False
        self._grip[idx] = protocol.GRIPPER_OPEN  # MetaWorld resets the hand with the fingers open
        for i in idx:
            self.infos[i] = {}
        return self._observe(idx)

    def step(self, actions: np.ndarray, mask: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Apply (N, 7) relative actions to the envs in `mask` (bool (N,), all if None); returns the observations."""
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, protocol.ACTION_DIM):
            raise ValueError(f"actions must have shape ({self.num_envs}, 7), got {actions.shape}")
        idx = np.arange(self.num_envs) if mask is None else np.flatnonzero(mask)
        mw = to_metaworld(actions)
        for i in idx:
            env = self.slots[i].env
            if env.curr_path_length >= env.max_path_length:
                raise ValueError(
                    f"env {i} ({self.slots[i].task}) is at max_path_length={env.max_path_length}: reset it first"
                )
            obs, _, _, _, info = env.step(mw[i])
            self._mw_obs[i] = obs
            self.success[i] = bool(info["success"])
            self.infos[i] = info
        self._grip[idx] = np.clip(actions[idx, 6], -1.0, 1.0)
        return self._observe(idx)

    def get_state(self) -> dict[str, np.ndarray]:
        """Copies of the batched state: robot_obs, scene_obs (float64), success (N,), and `metaworld_obs` (N, 39),
        MetaWorld's own state observation (what its scripted policies read)."""
        return {
            "robot_obs": self._robot.copy(),
            "scene_obs": self._scene.copy(),
            "success": self.success.copy(),
            "metaworld_obs": self._mw_obs.copy(),
        }

    def set_state(self, state: Any, indices: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        raise NotImplementedError(
            "MetaWorld envs are not restored from robot_obs/scene_obs; reset them with the episode's seed instead"
        )

    def render(self, indices: Sequence[int] | None = None) -> np.ndarray:
        """Static camera images (n, H, W, 3) uint8 of the current state of the envs in `indices` (all if None)."""
        idx = range(self.num_envs) if indices is None else indices
        return np.stack([self._render(self.slots[i], "static", self.image_size)[0] for i in idx])

    def close(self) -> None:
        for s in self.slots + [s for free in self._pool.values() for s in free]:
            if s.renderer is not None:
                s.renderer.close()
                s.renderer = None
            s.env.close()
        self._pool.clear()

    # -------------------------------------------------------------------------------- observation
    def _render(self, slot: _Slot, which: str, size: int) -> tuple[np.ndarray, np.ndarray | None]:
        r = self._renderer(slot)
        cam = self.cameras[which]
        return r.render(slot.env.data, cam, size, depth=self.depth, upright=slot.upright[cam])

    def _observe(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        for i in idx:
            slot, raw = self.slots[i], self._mw_obs[i]
            env = slot.env
            self._robot[i] = 0.0
            self._robot[i, :3] = env.tcp_center
            self._robot[i, 6] = raw[3] * GRIPPER_NORM_M
            self._robot[i, 7:14] = env.data.qpos[slot.joint_adr]
            self._robot[i, 14] = self._grip[i]
            self._scene[i] = 0.0
            self._scene[i, :14] = raw[OBJ]
            self._scene[i, 14:17] = raw[GOAL]
            if self.images:
                for which, size in (("static", self.image_size), ("gripper", self.gripper_size)):
                    rgb, depth = self._render(slot, which, size)
                    self._img[f"rgb_{which}"][i] = rgb
                    if depth is not None:
                        self._img[f"depth_{which}"][i] = depth
        obs = {k: v.copy() for k, v in self._img.items()}
        obs["robot_obs"] = self._robot.astype(np.float32)
        obs["scene_obs"] = self._scene.astype(np.float32)
        return obs
