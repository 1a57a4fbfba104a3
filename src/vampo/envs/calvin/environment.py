"""Real CALVIN as a plug-in: CALVIN's chains, envs and task checker, our chain loop (`vampo evaluate --env calvin`).

The same `run_chains` loop as the built-in benchmark (docs/design.md §6), on a `CalvinVecEnv` of `batch` PyBullet
envs (worker processes when batch > 1) built from calvin_env's scene config (`env.scene`, A–D) or from a CALVIN
dataset's validation config (`env.dataset_path`). Two protocols:

* chains (default): CALVIN's evaluation chains — its 1000 fixed chains of 5, or chains of 10 (L-CALVIN,
  `env.chain_len=10`) — each subtask instructed with CALVIN's validation sentence when calvin_agent is installed
  (else `env.annotations` or our own sentences); scored as success in a row and Avg Len.
* tasks (`env.tasks=[...]` or a group: articulated, blocks, experts, all): one-task episodes from CALVIN start
  states in which the task can start, `env.episodes_per_task` each — the per-task success table of the scripted
  experts (a task that needs a held block, a block in the drawer or a stack is preceded by the subtasks that set
  it up, `task_lead`; only its own attempts are counted).

`policy=expert` runs the scripted experts (`experts.py`), `random` uniform actions; both skip the cameras
(`env.render=auto`). `vampo data generate --env calvin` records expert chains in CALVIN's layout (`generate.py`).
Needs calvin_env (docs/calvin.md).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vampo.envs.calvin.generate import CalvinGenerate
from vampo.envs.chains import ChainTally, run_chains
from vampo.envs.protocol import EvalOutcome, EvalSettings, PolicyFactory, RandomController

log = logging.getLogger(__name__)

TASK_GROUPS = ("articulated", "blocks", "experts", "all")


@dataclass
class CalvinEval(EvalSettings):
    """Evaluation on real CALVIN (its 1000 fixed chains of 5 by default)."""

    name: str = "calvin"
    # CALVIN dataset root (e.g. .../dataset/task_D_D, or task_ABC_D for ABC→D): its validation/ configures the env.
    # Empty: calvin_env's own config of `scene`.
    dataset_path: str = ""
    # calvin_env scene A–D when no dataset_path is given (CALVIN evaluates on D).
    scene: str = "D"
    # CALVIN evaluates 1000 chains.
    num_chains: int = 1000
    # 5: CALVIN's chains (fewer keeps each chain's prefix); 6–10: L-CALVIN-style chains (10 = L-CALVIN).
    chain_len: int = 5
    # One-task episodes instead of chains: task names, or a group (articulated, blocks, experts, all).
    tasks: list[str] = field(default_factory=list)
    # Episodes per task in the one-task protocol.
    episodes_per_task: int = 20
    # PyBullet envs stepped together (with `hold`, one batched policy call per chunk); 1 is CALVIN's own setting.
    batch: int = 1
    # batch > 1: each env in its own worker process (parallel, one PyBullet client per process); false: clients
    # of this process.
    processes: bool = True
    # CALVIN's per-subtask step budget (EP_LEN).
    max_steps: int = 360
    # batch > 1: a learned policy's env whose chunk ran out waits, unstepped, until the batch's others' have, for
    # one full policy call per chunk (the chains are the same: docs/design.md §12); false: it re-plans at once.
    hold: bool = True
    # 0: CALVIN's fixed list; another seed draws num_chains of its 1000 sequences at random (and seeds L-CALVIN's
    # and the one-task start states).
    seed: int = 0
    # Render with PyBullet's EGL plugin instead of its CPU TinyRenderer (faster with a GPU; CPU EGL is slower).
    use_egl: bool = False
    # Cameras: "auto" (off for expert/random, which read the simulator state), "on", "off".
    render: str = "auto"
    # A YAML of task → instruction list (CALVIN's new_playtable_validation.yaml format); empty: calvin_agent's when
    # installed, else vampo's own sentences.
    annotations: str = ""

    def validate(self) -> None:
        from vampo.envs.calvin.sequences import TASKS
        from vampo.envs.calvin.sim import SCENES

        for key in ("num_chains", "batch", "max_steps", "episodes_per_task"):
            if getattr(self, key) < 1:
                raise ValueError(f"env.{key} must be >= 1, got {getattr(self, key)}")
        if not 1 <= self.chain_len <= 10:
            raise ValueError(f"env.chain_len must be in 1..10 (5: CALVIN, 10: L-CALVIN), got {self.chain_len}")
        if not self.dataset_path and self.scene not in SCENES:
            raise ValueError(f"env.scene must be one of {list(SCENES)}, got {self.scene!r}")
        if self.render not in ("auto", "on", "off"):
            raise ValueError(f"env.render must be auto, on or off, got {self.render!r}")
        bad = [t for t in self.tasks if t not in TASKS and t not in TASK_GROUPS]
        if bad:
            raise ValueError(f"env.tasks: unknown {bad} (CALVIN tasks or one of {list(TASK_GROUPS)})")
        if self.annotations and not Path(self.annotations).is_file():
            raise ValueError(f"env.annotations: file not found: {self.annotations}")


def resolve_tasks(names: Sequence[str]) -> list[str]:
    """Task names with the groups expanded, in CALVIN's task order."""
    from vampo.envs.calvin import experts
    from vampo.envs.calvin.sequences import TASKS

    blocks = tuple(t for t in TASKS if t not in experts.ARTICULATED)  # every task that moves a block
    groups = {"articulated": experts.ARTICULATED, "blocks": blocks, "experts": experts.SUPPORTED,
              "all": TASKS}  # fmt: skip
    want = set()
    for name in names:
        want |= set(groups.get(name, (name,)))
    return [t for t in TASKS if t in want]


def task_lead(task: str) -> tuple[str, ...]:
    """The subtasks that set up `task` when no CALVIN start state allows it: a held block, a block in the drawer,
    a stack (only the task's own attempts are scored; `_task_outcome`)."""
    if task in ("place_in_slider", "place_in_drawer", "stack_block"):
        return ("lift_red_block_table",)
    if task == "unstack_block":
        return ("lift_red_block_table", "stack_block")
    if task.startswith("lift_") and task.endswith("_drawer"):
        return (task.replace("_drawer", "_table"), "place_in_drawer")
    return ()


def task_episodes(tasks: Sequence[str], per_task: int, seed: int, scene: str) -> list[tuple[str, dict, tuple]]:
    """One-task episodes as (scene, start state, chain): the chain is the task, or its lead (`task_lead`) and then
    the task; start states are CALVIN's, all different while there are enough (`sequences.conditions_for`)."""
    from vampo.envs.calvin import sequences as seqs

    out = []
    for task in tasks:
        lead = task_lead(task)
        if lead:
            ok = [c for c in seqs.conditions_for(lead[0], 192, seed=seed) if seqs.chain_end(c, (*lead, task))]
            if not ok:
                raise ValueError(f"no CALVIN start state lets {' → '.join((*lead, task))} run")
            conds = [ok[i % len(ok)] for i in range(per_task)]
        else:
            conds = seqs.conditions_for(task, per_task, seed=seed)
        for c in conds:
            robot, scene_obs = seqs.initial_state(c)
            if scene != "D":  # CALVIN's start states are D's: blocks onto the scene's own surfaces
                from vampo.envs.calvin.sim import for_scene

                scene_obs = for_scene(scene_obs, scene)
            out.append((scene, {"robot_obs": robot, "scene_obs": scene_obs}, (*lead, task)))
    return out


class Calvin:
    """The CALVIN plug-in. `vec_env`, `sequences` and `annotations` replace CALVIN's own (a reused env, tests)."""

    name = "calvin"
    eval_settings = CalvinEval
    generate_settings = CalvinGenerate

    def __init__(self, vec_env: Any = None, sequences: Sequence | None = None,
                 annotations: dict[str, str] | None = None):  # fmt: skip
        self.vec_env, self.sequences, self.annotations = vec_env, sequences, annotations

    def _sequences(self, settings: CalvinEval) -> list:
        from vampo.envs.calvin.adapter import calvin_sequences

        seqs = self.sequences
        if seqs is None:
            if settings.tasks:
                return task_episodes(resolve_tasks(settings.tasks), settings.episodes_per_task, settings.seed,
                                     settings.scene)  # fmt: skip
            seqs = calvin_sequences(settings.num_chains, seed=settings.seed, chain_len=settings.chain_len,
                                    scene=settings.scene)  # fmt: skip
        return list(seqs)[: settings.num_chains] if not settings.tasks else list(seqs)

    def _instruction(self, settings: CalvinEval) -> tuple[Callable[[str], str], str]:
        from vampo.envs.calvin.adapter import calvin_annotations

        if self.annotations is not None:
            annotations, source = self.annotations, "given"
        else:
            annotations, source = calvin_annotations(settings.annotations or None)

        def instruction(task: str) -> str:
            if task not in annotations:
                raise ValueError(f"no CALVIN instruction for task {task!r} (instructions from {source})")
            return annotations[task]

        return instruction, source

    def _env(self, settings: CalvinEval, n: int, render: bool, depth: bool = False) -> Any:
        from vampo.envs.calvin.adapter import make_calvin_env

        if self.vec_env is not None:
            return self.vec_env
        return make_calvin_env(settings.dataset_path or None, n, scene=settings.scene, use_egl=settings.use_egl,
                               processes=settings.processes and n > 1, cameras_on=render, depth=depth)  # fmt: skip

    def evaluate(self, settings: CalvinEval, policy: str | PolicyFactory, seed: int, record: int = 0,
                 progress: bool = True) -> EvalOutcome:  # fmt: skip
        from vampo.envs.calvin.adapter import sequence_source

        settings.validate()
        t0 = time.time()
        sequences = self._sequences(settings)
        scripted = policy in ("expert", "random")
        instruction, source = (None, None) if scripted else self._instruction(settings)
        render = settings.render == "on" or (settings.render == "auto" and (not scripted or record > 0))
        width = min(settings.batch, len(sequences))
        env = self._env(settings, width, render)
        width = min(width, env.num_envs)
        geometry = _geometry(env) if policy == "expert" else None
        tally = ChainTally(record)
        try:
            for start in range(0, len(sequences), width):
                part = sequences[start : start + width]
                part_env = env if len(part) == env.num_envs else env.subset(len(part))
                if policy == "expert":
                    from vampo.envs.calvin.experts import CalvinExpertController

                    ctrl: Any = CalvinExpertController(geometry[: len(part)], seed=seed)
                elif policy == "random":
                    ctrl = RandomController(len(part), seed=seed + start)
                else:
                    ctrl = policy(len(part), instruction, first=start)
                tally.add(run_chains(ctrl, part, part_env, settings.max_steps, record=tally.videos_wanted,
                                     progress=progress, hold=settings.hold and callable(policy)))  # fmt: skip
                done = tally.completed
                log.info("CALVIN %d/%d, avg_len so far %.3f", len(done), len(sequences), np.mean(done))
        finally:
            if self.vec_env is None:
                env.close()
        info = {"benchmark": "calvin", "dataset_path": settings.dataset_path, "scene": settings.scene,
                "sequences": "one-task episodes" if settings.tasks else sequence_source(),
                "instructions": source, "rendered": render, "batch": width}  # fmt: skip
        if settings.tasks:
            return _task_outcome(tally, settings, info, time.time() - t0)
        outcome = tally.outcome(settings.chain_len)
        outcome.summary.update(info)
        return outcome

    def generate(self, out: Path, settings: Any, encoder: Any = None, progress: bool = True, overwrite: bool = False,
                 resume: bool = False) -> dict[str, Any]:  # fmt: skip
        from vampo.envs.calvin.generate import generate_split

        return generate_split(out, settings, encoder, progress=progress, overwrite=overwrite, resume=resume)

    def start_observations(self, settings: CalvinEval, n: int) -> tuple[dict[str, np.ndarray], list[str]]:
        """First observations of the first `n` CALVIN chains and each chain's first instruction."""
        seqs = self._sequences(settings)[:n]
        env = self._env(settings, min(settings.batch, len(seqs)), render=True)
        parts: list[dict[str, np.ndarray]] = []
        try:  # batch envs at a time (not one simulator per state): reset, read, reset the next ones
            for start in range(0, len(seqs), env.num_envs):
                part = seqs[start : start + env.num_envs]
                view = env if len(part) == env.num_envs else env.subset(len(part))
                states = {k: np.stack([np.asarray(st[k]) for _, st, _ in part]) for k in ("robot_obs", "scene_obs")}
                parts.append({k: np.asarray(v).copy() for k, v in view.reset(states=states).items()})
        finally:
            if self.vec_env is None:
                env.close()
        obs = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        instruction, _ = self._instruction(settings)
        return obs, [instruction(chain[0]) for _, _, chain in seqs]


def _geometry(env: Any) -> list[Any]:
    """Each env's handle geometry (our simulators); envs without it (fakes) get an empty dict."""
    return [e.geometry() if hasattr(e, "geometry") else {} for e in env.envs]


def _task_outcome(tally: ChainTally, settings: CalvinEval, info: dict[str, Any], wall: float) -> EvalOutcome:
    """The one-task protocol's table: per task attempts / successes over its own episodes ("episodes" metric)."""
    tasks = resolve_tasks(settings.tasks)
    per_task: dict[str, dict[str, Any]] = {}
    episodes = []
    for row in tally.chains:
        lead = len(row["chain"]) - 1  # a lift that gives the task its held block; its failures are not attempts
        episodes.append({"task": row["chain"][-1], "chain": row["chain"], "completed": row["completed"],
                         "attempted": row["completed"] >= lead, "success": row["completed"] == len(row["chain"])})
    for task in tasks:
        rows = [e for e in episodes if e["task"] == task and e["attempted"]]
        wins = sum(e["success"] for e in rows)
        per_task[task] = {"attempts": len(rows), "successes": wins, "success_rate": wins / max(1, len(rows)),
                          "episodes": sum(e["task"] == task for e in episodes)}  # fmt: skip
    summary = {
        "tasks": tasks,
        "episodes_per_task": settings.episodes_per_task,
        "max_steps": settings.max_steps,
        "mean_success": float(np.mean([t["success_rate"] for t in per_task.values()])),
        "num_episodes": len(episodes),
        "wall_s": round(wall, 2),
        **info,
    }
    videos = [(f"episode_{i:02d}", v) for i, v in enumerate(tally.videos)]
    return EvalOutcome("episodes", summary, per_task, episodes, videos, fps=15)


ENV = Calvin()
