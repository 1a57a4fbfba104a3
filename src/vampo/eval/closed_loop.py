"""Closed-loop evaluation by CALVIN's protocol (DESIGN.md §6), many chains at a time.

M chains run in one vectorised env; at every control step the envs whose action queue is empty get a new
chunk from ONE batched controller call (all K actions of a chunk are executed, as in VPP); after every env
step the oracle judges the current subtask from the state at its start and now. A subtask that succeeds
starts the next one (the controller is told, and re-plans at once); one that runs out of its step budget
ends the chain. The controller is anything with `begin` and `act` (a learned policy, the scripted
experts, random actions), so every baseline goes through the same loop.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from tqdm.auto import tqdm

from vampo.eval.protocol import summarize_chains


class Controller(Protocol):
    """What the chain loop drives. `mask` marks the envs concerned; other rows are ignored."""

    def begin(self, state: Mapping[str, np.ndarray], tasks: Sequence[str | None], mask: np.ndarray) -> None:
        """A new subtask `tasks[i]` starts now for every env i in `mask`."""

    def act(self, obs: Mapping[str, np.ndarray], state: Mapping[str, np.ndarray], mask: np.ndarray) -> np.ndarray:
        """Action chunks (N, K, 7) for the envs in `mask` (rows outside it may be anything)."""


Observer = Callable[[Mapping[str, np.ndarray], Mapping[str, np.ndarray], np.ndarray | None], None]


@dataclass
class ChainResult:
    scene: str
    chain: tuple[str, ...]
    completed: int = 0
    steps: list[int] = field(default_factory=list)  # env steps spent on each attempted subtask


@dataclass
class EvalResult:
    chains: list[ChainResult]
    summary: dict[str, Any]  # success_in_a_row, avg_len, avg_len_ci95, num_chains, chain_len
    per_task: dict[str, dict[str, float]]  # task → attempts, successes, success_rate
    videos: list[np.ndarray]  # (T, H, W, 3) uint8 static-camera frames of the first `record` chains

    def to_json(self) -> dict[str, Any]:
        return {
            **self.summary,
            "per_task": self.per_task,
            "chains": [{"scene": c.scene, "chain": list(c.chain), "completed": c.completed} for c in self.chains],
        }


class ChunkQueue:
    """Per-env action chunks (N, K, 7): the controller is asked only for the envs whose chunk has run out."""

    def __init__(self, n: int):
        self.n = n
        self.chunks: np.ndarray | None = None  # (N, K, 7)
        self.ptr = np.zeros(n, int)  # next action of each env's chunk

    def refill(self, controller: Controller, obs: Any, state: Any, active: np.ndarray) -> None:
        """One batched `controller.act` for the active envs whose chunk is spent (or dropped)."""
        need = active & (self.ptr >= (self.chunks.shape[1] if self.chunks is not None else 0))
        if not need.any():
            return
        chunk = np.asarray(controller.act(obs, state, need), dtype=np.float32)
        if chunk.ndim != 3 or chunk.shape[0] != self.n or chunk.shape[2] != 7:
            raise ValueError(f"controller returned actions of shape {chunk.shape}, expected ({self.n}, K, 7)")
        if self.chunks is None or self.chunks.shape[1] != chunk.shape[1]:
            self.chunks = np.zeros_like(chunk)
        self.chunks[need] = chunk[need]
        self.ptr[need] = 0

    def pop(self) -> np.ndarray:
        """This step's action of every env (N, 7); an env past its chunk repeats the last action."""
        a = self.chunks[np.arange(self.n), np.minimum(self.ptr, self.chunks.shape[1] - 1)]
        self.ptr += 1
        return a

    def drop(self, mask: np.ndarray) -> None:
        """Discard the rest of these envs' chunks (re-plan on the next refill)."""
        if self.chunks is not None:
            self.ptr[mask] = self.chunks.shape[1]


def run_chains(
    controller: Controller,
    sequences: Sequence[tuple[str, Mapping[str, np.ndarray], Sequence[str]]],
    max_steps: int = 360,
    image_size: int = 64,
    gripper_size: int = 32,
    record: int = 0,
    progress: bool = True,
    env: Any = None,
    observer: Observer | None = None,
) -> EvalResult:
    """Run every (scene, start state, chain) with `controller`; returns chain results and the summary.

    `env`: a pre-built VecEnv with one env per sequence and an `.oracle` (e.g. `vampo.envs.calvin.CalvinVecEnv`);
    None builds a `TabletopVecEnv` of the sequences' scenes (`image_size`, `gripper_size` apply only then).
    `observer(obs, state, action)` sees every step before it is executed (action (N, 7)) and, after the last
    one, the final observation with action None — how expert rollouts are recorded into a dataset.
    """
    if not sequences:
        raise ValueError("no evaluation sequences given")
    n = len(sequences)
    scenes = [s for s, _, _ in sequences]
    chains = [tuple(c) for _, _, c in sequences]
    lengths = np.array([len(c) for c in chains])
    if (lengths == 0).any():
        raise ValueError("every chain needs at least one subtask")
    if env is None:
        from vampo.envs.tabletop.env import TabletopVecEnv

        env = TabletopVecEnv(n, scenes, image_size, gripper_size)
    elif env.num_envs != n:
        raise ValueError(f"env has {env.num_envs} envs for {n} sequences (one env per sequence)")
    states = {k: np.stack([np.asarray(st[k]) for _, st, _ in sequences]) for k in ("robot_obs", "scene_obs")}
    obs = env.reset(states=states)
    results = [ChainResult(scenes[i], chains[i]) for i in range(n)]
    k = np.zeros(n, int)  # index of the current subtask
    active = np.ones(n, bool)
    sub_start = env.get_state()
    sub_steps = np.zeros(n, int)
    controller.begin(sub_start, [c[0] for c in chains], active.copy())
    queue = ChunkQueue(n)
    frames: list[np.ndarray] = []
    bar = tqdm(total=int(lengths.sum()), desc="subtasks", disable=not progress, leave=False)
    while active.any():
        state = env.get_state()
        queue.refill(controller, obs, state, active)
        a = queue.pop()  # (N, 7)
        if observer is not None:
            observer(obs, state, a)
        if record:
            frames.append(obs["rgb_static"][:record].copy())
        obs = env.step(a)
        sub_steps += active
        cur = [chains[i][min(k[i], lengths[i] - 1)] for i in range(n)]
        now = env.get_state()
        ok = env.oracle.success(sub_start, now, cur) & active
        timeout = active & ~ok & (sub_steps >= max_steps)
        for i in np.flatnonzero(ok | timeout):
            results[i].steps.append(int(sub_steps[i]))
        for i in np.flatnonzero(ok):
            results[i].completed += 1
        k += ok
        bar.update(int(ok.sum()) + int(sum(lengths[i] - k[i] for i in np.flatnonzero(timeout))))
        finished = ok & (k >= lengths)
        active &= ~finished & ~timeout
        nxt = ok & active
        if nxt.any():
            for key in sub_start:  # every key: an env's extra state (e.g. CALVIN's `info`) is the oracle's input too
                sub_start[key][nxt] = now[key][nxt]
            sub_steps[nxt] = 0
            queue.drop(nxt)  # the rest of the old chunk was for the old instruction: re-plan
            controller.begin(now, [chains[i][k[i]] if nxt[i] else None for i in range(n)], nxt)
    bar.close()
    if observer is not None:
        observer(obs, env.get_state(), None)
    if record:
        frames.append(obs["rgb_static"][:record].copy())
    chain_len = int(lengths.max())
    summary = summarize_chains([r.completed for r in results], chain_len)
    per_task: dict[str, dict[str, float]] = {}
    for r in results:
        for j in range(min(r.completed + 1, len(r.chain))):
            t = per_task.setdefault(r.chain[j], {"attempts": 0, "successes": 0})
            t["attempts"] += 1
            t["successes"] += int(j < r.completed)
    for t in per_task.values():
        t["success_rate"] = t["successes"] / t["attempts"]
    videos = [np.stack([f[i] for f in frames]) for i in range(min(record, n))] if record else []
    return EvalResult(results, summary, dict(sorted(per_task.items())), videos)


class ExpertController:
    """The scripted experts as a controller (K = 1): the benchmark's upper reference and the data recorder.

    `rng` (overrides `seed`) lets a caller share one generator with the rest of its sampling.
    """

    def __init__(
        self, scenes: Sequence[str], noise: float = 0.0, seed: int = 0, rng: np.random.Generator | None = None
    ):
        from vampo.envs.tabletop.experts import TabletopExpert

        self.expert = TabletopExpert(
            list(scenes), noise=noise, rng=rng if rng is not None else np.random.default_rng(seed)
        )

    def begin(self, state, tasks, mask):
        self.expert.begin(state, tasks, mask)

    def act(self, obs, state, mask):
        return self.expert.act(state)[:, None, :]  # (N, 1, 7)


class RandomController:
    """Uniform random relative actions (K = 1): the benchmark's lower reference."""

    def __init__(self, n: int, seed: int = 0):
        self.n = n
        self.rng = np.random.default_rng(seed)

    def begin(self, state, tasks, mask):
        pass

    def act(self, obs, state, mask):
        return self.rng.uniform(-1, 1, size=(self.n, 1, 7)).astype(np.float32)


class PolicyController:
    """A learned policy with `predict_actions(obs_batch, lang_emb_batch, generator) -> (B, K, 7)`.

    Instructions are the tabletop's evaluation paraphrases (kept apart from training ones) unless `instruction`
    maps task → sentence (MetaWorld's task sentences, CALVIN's validation annotations); each is embedded once
    per subtask. Only the envs that need a new chunk are passed to the policy, in one batched call.
    """

    def __init__(self, policy: Any, n: int, encoder: Any, cameras: Sequence[str], seed: int = 0,
                 instruction_split: str = "eval", instruction: Callable[[str], str] | None = None):  # fmt: skip
        from vampo.envs.tabletop.instructions import instructions

        self.policy = policy
        self.encoder = encoder
        self.cameras = tuple(cameras)
        self.lang = np.zeros((n, encoder.dim), np.float32)
        self.generator = torch.Generator().manual_seed(seed)
        self._instruction = instruction or (lambda task: instructions(task, instruction_split)[0])

    def begin(self, state, tasks, mask):
        idx = np.flatnonzero(mask)
        if idx.size:
            self.lang[idx] = self.encoder.encode([self._instruction(tasks[i]) for i in idx])

    def act(self, obs, state, mask):
        idx = np.flatnonzero(mask)
        batch = {cam: obs[cam][idx] for cam in self.cameras}
        if "robot_obs" in obs:  # proprioception, for heads that read it
            batch["robot_obs"] = np.asarray(obs["robot_obs"])[idx]
        chunk = self.policy.predict_actions(batch, self.lang[idx], self.generator)  # (b, K, 7)
        chunk = chunk.detach().cpu().numpy() if isinstance(chunk, torch.Tensor) else np.asarray(chunk)
        out = np.zeros((mask.shape[0], chunk.shape[1], 7), np.float32)
        out[idx] = chunk
        return out
