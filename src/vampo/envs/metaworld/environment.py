"""MetaWorld as a plug-in: per-task success over seeded episodes (VPP's MetaWorld table), experts, data.

As VPP's MetaWorld evaluation: every task gets `episodes_per_task` episodes of at most `max_steps` (500, MetaWorld's
horizon) steps; an episode succeeds if the task's `info["success"]` turns true within it; the headline is the
mean over tasks of the per-task success rate. Episode e of task t is reset with `episode_seed(seed, t, e)`, so
results do not depend on `batch`. Jobs run episode-major (all tasks' episode 0, then episode 1, …) in batches of
`batch` envs stepped in lockstep; one batched policy call per control step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vampo.envs.metaworld.generate import MetaWorldGenerate, generate_split
from vampo.envs.protocol import EvalOutcome, EvalSettings, PolicyFactory, RandomController


@dataclass
class MetaWorldEval(EvalSettings):
    """Evaluation on MetaWorld: seeded episodes per task, success if `info["success"]` turns true in time."""

    name: str = "metaworld"
    # "mt10", "mt50", or task names ("reach-v3,push-v3" or a list).
    tasks: str | list[str] = "mt10"
    # Seeded episodes per task (MetaWorld's evaluation uses 50; 10 keeps a CPU run short).
    episodes_per_task: int = 10
    # MetaWorld's horizon.
    max_steps: int = 500
    # Fixes every episode's object and goal layout.
    seed: int = 0
    # Envs stepped together (a multiple of the number of tasks reuses each env across episodes).
    batch: int = 10
    # Camera image sizes (the tiny policy's VAE resizes to its own input size).
    image_size: int = 64
    gripper_size: int = 32
    # Cameras: the static view (rendered upright) and the wrist view.
    static_camera: str = "corner"
    gripper_camera: str = "gripperPOV"
    # Expert action noise (std of the MetaWorld xyz action); 0 is the clean reference.
    expert_noise: float = 0.0

    def validate(self) -> None:
        for key in ("episodes_per_task", "batch", "max_steps", "image_size", "gripper_size"):
            if getattr(self, key) < 1:
                raise ValueError(f"env.{key} must be >= 1, got {getattr(self, key)}")
        if not self.expert_noise >= 0:
            raise ValueError(f"env.expert_noise must be >= 0, got {self.expert_noise}")


class MetaWorld:
    """The MetaWorld plug-in (see `vampo.envs.protocol.Environment`)."""

    name = "metaworld"
    eval_settings = MetaWorldEval
    generate_settings = MetaWorldGenerate

    def evaluate(self, settings: MetaWorldEval, policy: str | PolicyFactory, seed: int, record: int = 0,
                 progress: bool = True) -> EvalOutcome:  # fmt: skip
        from tqdm import tqdm

        from vampo.envs.metaworld.env import MetaWorldVecEnv
        from vampo.envs.metaworld.rollout import ExpertController, episode_seed, run_episodes
        from vampo.envs.metaworld.tasks import instruction, resolve_tasks

        settings.validate()
        tasks = resolve_tasks(settings.tasks)
        jobs = [(t, e, episode_seed(settings.seed, t, e)) for e in range(settings.episodes_per_task) for t in tasks]
        n = min(settings.batch, len(jobs))
        scripted = policy in ("expert", "random")
        env = MetaWorldVecEnv([t for t, _, _ in jobs[:n]], settings.image_size, settings.gripper_size,
                              images=not scripted, static_camera=settings.static_camera,
                              gripper_camera=settings.gripper_camera, max_path_length=settings.max_steps)  # fmt: skip
        if policy == "expert":
            ctrl: Any = ExpertController(n, noise=settings.expert_noise, seed=seed)
        elif policy == "random":
            ctrl = RandomController(n, seed=seed)
        else:
            ctrl = None  # a learned policy's controller is made per batch: its envs' noise is seeded by episode
        episodes: list[dict[str, Any]] = []
        videos: list[tuple[str, np.ndarray]] = []
        bar = tqdm(total=len(jobs), desc="metaworld episodes", unit="ep", disable=not progress)
        try:
            for start in range(0, len(jobs), n):
                part = jobs[start : start + n]
                if not scripted:
                    ctrl = policy(n, instruction, first=start)  # one sentence per MetaWorld task
                eps = run_episodes(env, ctrl, [t for t, _, _ in part], [s for _, _, s in part], settings.max_steps,
                                   video=max(0, record - len(videos)))  # fmt: skip
                for (task, e, ep_seed), ep in zip(part, eps, strict=True):
                    episodes.append({"task": task, "episode": e, "seed": ep_seed, "success": ep.success,
                                     "steps": ep.steps})  # fmt: skip
                    if ep.video is not None:
                        videos.append((f"{task}_{e:02d}", ep.video))
                bar.update(len(part))
        finally:
            bar.close()
            env.close()
        per_task: dict[str, dict[str, Any]] = {}
        for task in tasks:
            rows = [r for r in episodes if r["task"] == task]
            succ = [r for r in rows if r["success"]]
            per_task[task] = {
                "attempts": len(rows),
                "successes": len(succ),
                "success_rate": len(succ) / len(rows),
                "mean_steps_to_success": float(np.mean([r["steps"] for r in succ])) if succ else None,
            }
        summary = {
            "tasks": tasks,
            "episodes_per_task": settings.episodes_per_task,
            "max_steps": settings.max_steps,
            "mean_success": float(np.mean([p["success_rate"] for p in per_task.values()])),
            "num_episodes": len(episodes),
        }
        return EvalOutcome("episodes", summary, per_task, episodes, videos, fps=20)

    def generate(self, out: Path, settings: MetaWorldGenerate, encoder: Any = None, progress: bool = True,
                 overwrite: bool = False, resume: bool = False) -> dict[str, Any]:  # fmt: skip
        return generate_split(out, settings, encoder, progress=progress, overwrite=overwrite, resume=resume)

    def start_observations(self, settings: MetaWorldEval, n: int) -> tuple[dict[str, np.ndarray], list[str]]:
        """First observations of the first `n` evaluation episodes (episode-major, as `evaluate` runs them)."""
        from vampo.envs.metaworld.env import MetaWorldVecEnv
        from vampo.envs.metaworld.rollout import episode_seed
        from vampo.envs.metaworld.tasks import instruction, resolve_tasks

        tasks = resolve_tasks(settings.tasks)
        jobs = [(t, episode_seed(settings.seed, t, e)) for e in range(-(-n // len(tasks))) for t in tasks][:n]
        env = MetaWorldVecEnv([t for t, _ in jobs], settings.image_size, settings.gripper_size, images=True,
                              static_camera=settings.static_camera, gripper_camera=settings.gripper_camera,
                              max_path_length=settings.max_steps)  # fmt: skip
        try:
            obs = env.reset(seeds=[s for _, s in jobs], tasks=[t for t, _ in jobs], indices=np.arange(len(jobs)))
        finally:
            env.close()
        return {k: np.asarray(v).copy() for k, v in obs.items()}, [instruction(t) for t, _ in jobs]


ENV = MetaWorld()
