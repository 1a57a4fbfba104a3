"""Run instruction chains with the scripted experts in one vectorised env (CALVIN's protocol: a chain stops
at the first subtask not completed within `max_steps`), optionally recording every frame for a dataset."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from vampo.envs.tabletop import scene as S
from vampo.envs.tabletop.env import TabletopVecEnv
from vampo.envs.tabletop.experts import TabletopExpert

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
) -> list[ChainRollout]:
    """Execute every chain with the experts, all envs batched; returns one `ChainRollout` per chain."""
    n = len(chains)
    env = TabletopVecEnv(n, list(scenes), image_size, gripper_size, depth=depth and record, render=record,
                         gripper_filter="bilinear")  # fmt: skip
    obs = env.reset(states={k: np.stack([np.asarray(s[k]) for s in states]) for k in ("robot_obs", "scene_obs")})
    expert = TabletopExpert(env.layout, noise=noise, rng=rng)
    results = [ChainRollout(scenes[i], tuple(chains[i])) for i in range(n)]
    k = np.zeros(n, int)
    active = np.array([len(c) > 0 for c in chains])
    sub_start = env.get_state()
    sub_steps = np.zeros(n, int)
    expert.begin(sub_start, [c[0] if len(c) else None for c in chains])
    keys = [key for key in FRAME_KEYS if key in obs]
    rec = {key: [] for key in keys} if record else None
    rec_rel, rec_abs = [], []
    t = 0
    while active.any():
        state = env.get_state()
        a = expert.act(state)
        if record:
            for key in keys:
                rec[key].append(obs[key])
            rec_rel.append(a.astype(np.float64))
            rec_abs.append(absolute_actions(state["robot_obs"], a.astype(np.float64)))
        obs = env.step(a)
        t += 1
        sub_steps += active
        cur = [chains[i][k[i]] if active[i] else chains[i][0] if len(chains[i]) else "open_drawer" for i in range(n)]
        ok = env.oracle.success(sub_start, env.get_state(), cur) & active
        timeout = active & ~ok & (sub_steps >= max_steps)
        for i in np.flatnonzero(ok):
            results[i].completed += 1
            results[i].success_frames.append(t)
        k += ok
        finished = ok & (k >= np.array([len(c) for c in chains]))
        active &= ~finished & ~timeout
        nxt = ok & active
        if nxt.any():
            new_state = env.get_state()
            for key in ("robot_obs", "scene_obs"):
                sub_start[key][nxt] = new_state[key][nxt]
            sub_steps[nxt] = 0
            expert.begin(new_state, [chains[i][k[i]] if nxt[i] else None for i in range(n)], mask=nxt)
    if record:
        for key in keys:
            rec[key].append(obs[key])
        last = env.get_state()
        stop = np.zeros((n, 7))
        stop[:, 6] = last["robot_obs"][:, S.GRIP_ACTION]
        rec_rel.append(stop)
        rec_abs.append(absolute_actions(last["robot_obs"], stop))
        stacked = {key: np.stack(v, 1) for key, v in rec.items()}  # (N, T+1, ...)
        rel, ab = np.stack(rec_rel, 1), np.stack(rec_abs, 1)
        for i, r in enumerate(results):
            end = r.success_frames[-1] if r.success_frames else 0
            r.frames = {key: v[i, : end + 1] for key, v in stacked.items()}
            r.rel_actions = rel[i, : end + 1].copy()
            r.actions = ab[i, : end + 1].copy()
            r.rel_actions[end, :6] = 0.0  # the episode's last frame: a zero-motion action
            r.actions[end] = absolute_actions(
                r.frames["robot_obs"][end : end + 1].astype(np.float64), r.rel_actions[end : end + 1]
            )[0]
    return results
