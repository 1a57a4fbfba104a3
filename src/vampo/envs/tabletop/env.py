"""`TabletopVecEnv` (N envs, numpy-batched step and render) and the gymnasium `TabletopEnv` around it."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from vampo.envs import protocol
from vampo.envs.tabletop import physics
from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.render import Renderer
from vampo.envs.tabletop.scene import LayoutBatch, sample_start_state
from vampo.envs.tabletop.tasks import TaskOracle


def _check_state(state: Mapping[str, np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    robot = np.asarray(state["robot_obs"], dtype=np.float64).reshape(-1, S.ROBOT_OBS_DIM)
    scene = np.asarray(state["scene_obs"], dtype=np.float64).reshape(-1, S.SCENE_OBS_DIM)
    if robot.shape[0] != n or scene.shape[0] != n:
        raise ValueError(f"state has {robot.shape[0]} robot_obs / {scene.shape[0]} scene_obs rows, expected {n}")
    return robot, scene


class TabletopVecEnv:
    """N tabletop envs stepped and rendered together (one numpy call per part, no per-env loops).

    `scenes` gives each env's variant (one name for all, or one per env). `step` returns the observation
    batch only; success is judged by `self.oracle.success(start_state, self.get_state(), tasks)`.
    """

    def __init__(
        self,
        num_envs: int,
        scenes: str | Sequence[str] = "A",
        image_size: int = 64,
        gripper_size: int = 32,
        depth: bool = False,
        render: bool = True,
        # Gripper-camera resampling. Demonstrations are recorded with "bilinear"; a policy evaluated on "nearest"
        # sees gripper images 3/255 off on average (up to 113) from those it was trained on.
        gripper_filter: str = "bilinear",
    ):
        self.num_envs = int(num_envs)
        self.render_images = render  # False: observations hold robot_obs and scene_obs only (fast, for experts)
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.renderer = Renderer(image_size, gripper_size, depth, gripper_filter)
        self._set_scenes(scenes)
        self.robot = np.zeros((self.num_envs, S.ROBOT_OBS_DIM))
        self.scene = np.zeros((self.num_envs, S.SCENE_OBS_DIM))
        self._last: dict[str, np.ndarray] | None = None

    @classmethod
    def for_sequences(cls, sequences: Sequence[tuple[str, Any, Any]], image_size: int = 64, gripper_size: int = 32,
                      **kw: Any) -> TabletopVecEnv:  # fmt: skip
        """One env per (scene, start state, chain) sequence, in its scene variant (what `run_chains` steps)."""
        return cls(len(sequences), [s for s, _, _ in sequences], image_size, gripper_size, **kw)

    def _set_scenes(self, scenes: str | Sequence[str]) -> None:
        names = [scenes] * self.num_envs if isinstance(scenes, str) else list(scenes)
        if len(names) != self.num_envs:
            raise ValueError(f"got {len(names)} scene names for {self.num_envs} envs")
        self.layout = LayoutBatch(names)
        self.oracle = TaskOracle(names)

    @property
    def scenes(self) -> tuple[str, ...]:
        return self.layout.scenes

    def reset(
        self,
        seed: int | None = None,
        scenes: str | Sequence[str] | None = None,
        states: Mapping[str, np.ndarray] | None = None,
        rng: np.random.Generator | None = None,
    ) -> dict[str, np.ndarray]:
        """Reset every env to `states` (batched robot_obs/scene_obs) or to random start states."""
        if scenes is not None:
            self._set_scenes(scenes)
        if states is not None:
            self.robot, self.scene = _check_state(states, self.num_envs)
        else:
            rng = rng if rng is not None else np.random.default_rng(seed)
            starts = [sample_start_state(s, rng) for s in self.scenes]
            self.robot = np.stack([st["robot_obs"] for st in starts])
            self.scene = np.stack([st["scene_obs"] for st in starts])
        return self._observe()

    def set_state(self, state: Mapping[str, np.ndarray], indices: Sequence[int] | None = None) -> dict[str, np.ndarray]:
        """Overwrite the state of some envs (all when `indices` is None) and return the new observation."""
        idx = np.arange(self.num_envs) if indices is None else np.asarray(indices, dtype=int)
        robot, scene = _check_state(state, len(idx))
        self.robot[idx], self.scene[idx] = robot, scene
        return self._observe()

    def get_state(self) -> dict[str, np.ndarray]:
        """Copies of the batched state (float64): what the oracle and the experts read."""
        return {"robot_obs": self.robot.copy(), "scene_obs": self.scene.copy()}

    def step(self, actions: np.ndarray, moving: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Apply (N, 7) relative actions and return the new observation batch. With `moving` (N,) bool only those
        envs are stepped and rendered, the others keep their state and images (each env's physics and image are
        rows of their own, so the moving ones come out as in a full step)."""
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs, protocol.ACTION_DIM):
            raise ValueError(f"actions must have shape ({self.num_envs}, 7), got {actions.shape}")
        if moving is None:
            self.robot, self.scene = physics.step(self.robot, self.scene, actions, self.layout)
            return self._observe()
        # only the moving envs are stepped and rendered (held and ended chains are most of a batch's tail)
        m = protocol.moving_mask(moving, self.num_envs)
        robot, scene = self.robot.copy(), self.scene.copy()
        layout = self.layout.subset(np.flatnonzero(m))
        if m.any():
            robot[m], scene[m] = physics.step(self.robot[m], self.scene[m], actions[m], layout)
        self.robot, self.scene = robot, scene
        if self._last is None or not self.render_images:
            return self._observe()
        obs = {k: v.copy() for k, v in self._last.items()}
        if m.any():
            for k, v in self.renderer.render(robot[m], scene[m], layout).items():
                obs[k][m] = v
        obs["robot_obs"] = robot.astype(np.float32)
        obs["scene_obs"] = scene.astype(np.float32)
        self._last = obs
        return obs

    def render(self) -> np.ndarray:
        """Static camera images of the current state, (N, H, W, 3) uint8."""
        if self._last is not None and "rgb_static" in self._last:
            return self._last["rgb_static"]
        return self.renderer.render(self.robot, self.scene, self.layout)["rgb_static"]

    def _observe(self) -> dict[str, np.ndarray]:
        obs = self.renderer.render(self.robot, self.scene, self.layout) if self.render_images else {}
        obs["robot_obs"] = self.robot.astype(np.float32)
        obs["scene_obs"] = self.scene.astype(np.float32)
        self._last = obs
        return obs


class TabletopEnv(gym.Env):
    """Gymnasium single-env API over `TabletopVecEnv(1)`.

    `reset(seed=..., options={"scene": "A", "state": {"robot_obs": ..., "scene_obs": ...}, "task": name})`;
    with a task, `step` rewards 1 and terminates when the oracle reports it done since the reset.
    `info["completed_tasks"]` lists every task completed since the reset.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, scene: str = "A", image_size: int = 64, gripper_size: int = 32, depth: bool = False,
                 max_episode_steps: int = 360, render_mode: str | None = "rgb_array"):  # fmt: skip
        self.vec = TabletopVecEnv(1, scene, image_size, gripper_size, depth)
        self.render_mode = render_mode
        self.max_episode_steps = max_episode_steps
        h, g = image_size, gripper_size
        spaces = {
            "rgb_static": gym.spaces.Box(0, 255, (h, h, 3), np.uint8),
            "rgb_gripper": gym.spaces.Box(0, 255, (g, g, 3), np.uint8),
            "robot_obs": gym.spaces.Box(-np.inf, np.inf, (S.ROBOT_OBS_DIM,), np.float32),
            "scene_obs": gym.spaces.Box(-np.inf, np.inf, (S.SCENE_OBS_DIM,), np.float32),
        }
        if depth:
            spaces["depth_static"] = gym.spaces.Box(0, np.inf, (h, h), np.float32)
            spaces["depth_gripper"] = gym.spaces.Box(0, np.inf, (g, g), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (protocol.ACTION_DIM,), np.float32)
        self._start: dict[str, np.ndarray] | None = None
        self._task: str | None = None
        self._t = 0

    @property
    def scene(self) -> str:
        return self.vec.scenes[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"scene", "state", "task"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; known: scene, state, task")
        state = options.get("state")
        states = None if state is None else {k: np.asarray(state[k])[None] for k in ("robot_obs", "scene_obs")}
        obs = self.vec.reset(scenes=options.get("scene"), states=states, rng=self.np_random)
        self._start = self.vec.get_state()
        self._task = options.get("task")
        if self._task is not None:
            from vampo.envs.tabletop.tasks import task_id

            task_id(self._task)
        self._t = 0
        return _single(obs), {"scene": self.scene}

    def step(self, action: np.ndarray):
        obs = self.vec.step(np.asarray(action, dtype=np.float32).reshape(1, protocol.ACTION_DIM))
        self._t += 1
        done = self.vec.oracle.tasks_completed(
            {k: v[0] for k, v in self._start.items()}, {k: v[0] for k, v in self.vec.get_state().items()}
        )
        success = self._task is not None and self._task in done
        truncated = self._t >= self.max_episode_steps
        return _single(obs), float(success), bool(success), bool(truncated), {"completed_tasks": done}

    def render(self) -> np.ndarray:
        return self.vec.render()[0]

    def get_state(self) -> dict[str, np.ndarray]:
        return {k: v[0] for k, v in self.vec.get_state().items()}


def _single(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v[0] for k, v in obs.items()}
