"""CALVIN's chain protocol (docs/design.md §6), many chains at a time: the loop of every chain benchmark.

M chains run in one vectorised env; at every control step the envs whose action queue is empty get a new
chunk from ONE batched controller call (all K actions of a chunk are executed, as in VPP); after every env
step the oracle judges the current subtask from the state at its start and now. A subtask that succeeds
starts the next one (the controller is told, and re-plans at once); one that runs out of its step budget
ends the chain. The controller is anything with `begin` and `act` (a learned policy, the scripted
experts, random actions), so every baseline goes through the same loop. With `hold`, an env whose chunk
ran out waits unstepped until every active env's has, so a learned policy is called for all of them at once
(docs/design.md §12): the chains are the same, the calls fuller.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from vampo.envs.protocol import ChunkQueue, Controller, EvalOutcome
from vampo.eval.protocol import summarize_chains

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
            # steps: env steps of each attempted subtask (a failed one ran out of max_steps), for the step budget
            "chains": [
                {"scene": c.scene, "chain": list(c.chain), "completed": c.completed, "steps": c.steps}
                for c in self.chains
            ],
        }


def run_chains(
    controller: Controller,
    sequences: Sequence[tuple[str, Mapping[str, np.ndarray], Sequence[str]]],
    env: Any,
    max_steps: int = 360,
    record: int = 0,
    progress: bool = True,
    observer: Observer | None = None,
    position: int = 0,
    hold: bool = False,
) -> EvalResult:
    """Run every (scene, start state, chain) with `controller` in `env`; returns chain results and the summary.

    `env`: a VecEnv with one env per sequence and an `.oracle` (`TabletopVecEnv.for_sequences`, `CalvinVecEnv`).
    `observer(obs, state, action)` sees every step before it is executed (action (N, 7)) and, after the last
    one, the final observation with action None — how expert rollouts are recorded into a dataset. `position`:
    the progress bar's line (batches evaluated side by side in worker processes each keep their own).
    `hold`: an env whose chunk has run out (or was dropped at a subtask's end) is not stepped until every active
    env's has, then all get theirs from one call. A waiting env spends no step of its budget and its observation
    does not change, so each chain's steps and inputs are those it has without holding (and, with per-chain
    noise, its policy draws): only the calls change, one per chunk instead of one per step for whichever envs ran
    out. Needs `env.step(actions, moving)`; videos then show each chain's own steps only, to its end.
    """
    if not sequences:
        raise ValueError("no evaluation sequences given")
    if hold and observer is not None:
        raise ValueError("run_chains: hold=True cannot record with an observer (it sees every env at every step)")
    n = len(sequences)
    scenes = [s for s, _, _ in sequences]
    chains = [tuple(c) for _, _, c in sequences]
    lengths = np.array([len(c) for c in chains])
    if (lengths == 0).any():
        raise ValueError("every chain needs at least one subtask")
    if env.num_envs != n:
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
    frames = [[obs["rgb_static"][i].copy()] for i in range(min(record, n))]  # each recorded chain's frames
    bar = tqdm(total=int(lengths.sum()), desc="subtasks", disable=not progress, leave=False, position=position)
    while active.any():
        state = env.get_state()
        spent = queue.spent() & active
        if hold and spent.any() and not spent[active].all():
            moving = active & ~spent  # the spent wait (unstepped) for the others' chunks to run out
        else:
            queue.refill(controller, obs, state, active)
            moving = active.copy()
        a = queue.pop()  # (N, 7)
        if observer is not None:
            observer(obs, state, a)
        obs = env.step(a, moving) if hold else env.step(a)  # without hold, ended chains step on, unjudged
        for i, f in enumerate(frames):
            if moving[i] or not hold:
                f.append(obs["rgb_static"][i].copy())
        sub_steps += moving
        cur = [chains[i][min(k[i], lengths[i] - 1)] for i in range(n)]
        now = env.get_state()
        ok = env.oracle.success(sub_start, now, cur) & moving
        timeout = moving & ~ok & (sub_steps >= max_steps)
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
    videos = [np.stack(f) for f in frames]
    return EvalResult(results, summary, dict(sorted(per_task.items())), videos)


class ChainTally:
    """Chain results gathered over batches of `run_chains`, as one `EvalOutcome`."""

    def __init__(self, record: int = 0):
        self.record = record  # chains whose video is kept
        self.completed: list[int] = []
        self.per_task: dict[str, dict[str, float]] = {}
        self.chains: list[dict[str, Any]] = []
        self.videos: list[np.ndarray] = []
        self.t0 = time.time()

    @property
    def videos_wanted(self) -> int:
        return max(0, self.record - len(self.videos))

    def add(self, res: EvalResult) -> None:
        """Fold in one `run_chains` result."""
        self.completed += [c.completed for c in res.chains]
        self.chains += res.to_json()["chains"]
        self.videos += res.videos
        for task, t in res.per_task.items():
            acc = self.per_task.setdefault(task, {"attempts": 0, "successes": 0})
            acc["attempts"] += t["attempts"]
            acc["successes"] += t["successes"]

    def outcome(self, chain_len: int) -> EvalOutcome:
        for t in self.per_task.values():
            t["success_rate"] = t["successes"] / t["attempts"]
        summary = summarize_chains(self.completed, chain_len)
        summary["wall_s"] = round(time.time() - self.t0, 2)
        videos = [(f"chain_{i:02d}", v) for i, v in enumerate(self.videos)]
        return EvalOutcome("chains", summary, dict(sorted(self.per_task.items())), self.chains, videos, fps=15)
