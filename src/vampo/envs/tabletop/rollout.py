"""Run instruction chains with the scripted experts in one vectorised env (CALVIN's protocol: a chain stops
at the first subtask not completed within `max_steps`), optionally recording every frame for a dataset."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from vampo.envs.chains import run_chains
from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.env import TabletopVecEnv
from vampo.envs.tabletop.experts import SPEED, ExpertController

FRAME_KEYS = ("rgb_static", "rgb_gripper", "depth_static", "depth_gripper", "robot_obs", "scene_obs")


@dataclass
class ChainRollout:
    """One executed chain. With recording: `frames[key]` (T+1, ...), `rel_actions`/`actions` (T+1, 7) (the last
    frame gets a zero-motion action), `success_frames[k]` = frame at which subtask k was judged done."""

    scene: str
    chain: tuple[str, ...]
    completed: int = 0
    success_frames: list[int] = field(default_factory=list)
    frames: dict[str, np.ndarray] | None = None
    rel_actions: np.ndarray | None = None
    actions: np.ndarray | None = None


def absolute_actions(robot_obs: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """CALVIN's absolute action for a relative one: target tcp position, target euler, gripper, (N, 7)."""
    out = np.empty((rel.shape[0], 7))
    out[:, :3] = robot_obs[:, S.TCP] + rel[:, :3] / 50.0
    out[:, 3:6] = robot_obs[:, 3:6] + rel[:, 3:6] / 20.0
    out[:, 6] = rel[:, 6]
    return out


def run_expert_chains(
    scenes: Sequence[str],
    states: Sequence[Mapping[str, np.ndarray]],
    chains: Sequence[Sequence[str]],
    rng: np.random.Generator,
    max_steps: int = 360,
    noise: float = 0.1,
    record: bool = False,
    image_size: int = 64,
    gripper_size: int = 32,
    depth: bool = True,
    speed: tuple[float, float] = SPEED,
) -> list[ChainRollout]:
    """Execute every chain with the experts, all envs batched, through the evaluation's chain loop
    (`vampo.envs.chains.run_chains`); returns one `ChainRollout` per chain."""
    n = len(chains)
    env = TabletopVecEnv(n, list(scenes), image_size, gripper_size, depth=depth and record, render=record)
    recorder = _Recorder() if record else None
    sequences = [(scenes[i], states[i], tuple(chains[i])) for i in range(n)]
    ctrl = ExpertController(list(scenes), noise=noise, rng=rng, speed=speed)
    out = run_chains(ctrl, sequences, env, max_steps=max_steps, progress=False, observer=recorder)
    results = []
    for r in out.chains:
        done_at = np.cumsum(r.steps[: r.completed]).tolist()  # an env is active from t = 0 until its chain ends
        results.append(ChainRollout(r.scene, r.chain, r.completed, done_at))
    if recorder is not None:
        recorder.cut(results)
    return results


class _Recorder:
    """Chain-loop observer that keeps every frame and the relative and absolute action taken from it."""

    def __init__(self) -> None:
        self.obs: dict[str, list[np.ndarray]] = {}
        self.rel: list[np.ndarray] = []
        self.abs: list[np.ndarray] = []

    def __call__(self, obs: Mapping[str, np.ndarray], state: Mapping[str, np.ndarray], a: np.ndarray | None) -> None:
        for key in FRAME_KEYS:
            if key in obs:
                self.obs.setdefault(key, []).append(obs[key])
        if a is None:  # the final frame: a zero-motion action that keeps the gripper as it is
            a = np.zeros((state["robot_obs"].shape[0], 7))
            a[:, 6] = state["robot_obs"][:, S.GRIP_ACTION]
        rel = np.asarray(a, dtype=np.float64)
        self.rel.append(rel)
        self.abs.append(absolute_actions(state["robot_obs"], rel))

    def cut(self, results: list[ChainRollout]) -> None:
        """Each chain's frames up to its last success (frame 0 only if none), ending in a zero-motion action."""
        stacked = {key: np.stack(v, 1) for key, v in self.obs.items()}  # (N, T+1, ...)
        rel, ab = np.stack(self.rel, 1), np.stack(self.abs, 1)  # (N, T+1, 7)
        for i, r in enumerate(results):
            end = r.success_frames[-1] if r.success_frames else 0
            r.frames = {key: v[i, : end + 1] for key, v in stacked.items()}
            r.rel_actions = rel[i, : end + 1].copy()
            r.actions = ab[i, : end + 1].copy()
            r.rel_actions[end, :6] = 0.0
            r.actions[end] = absolute_actions(
                r.frames["robot_obs"][end : end + 1].astype(np.float64), r.rel_actions[end : end + 1]
            )[0]
