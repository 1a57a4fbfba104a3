"""`vampo evaluate --env metaworld`: per-task success over seeded MetaWorld episodes, averaged over tasks.

As VPP's MetaWorld table: every task gets `episodes_per_task` episodes of at most `max_steps` (500, MetaWorld's
horizon) steps; an episode succeeds if the task's `info["success"]` turns true within it; the headline is the
mean over tasks of the per-task success rate. Episode e of task t is reset with `episode_seed(seed, t, e)`, so
results do not depend on `batch`. Jobs are run episode-major (all tasks' episode 0, then episode 1, …) in
batches of `batch` envs stepped in lockstep; one batched policy call per control step.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vampo.runlog import RunLog

log = logging.getLogger(__name__)

STAGE = "evaluate_metaworld"
REFERENCE_POLICIES = ("expert", "random")


@dataclass
class MetaWorldEvaluateConfig:
    # "expert" (MetaWorld's scripted policies), "random", "shipped" (the packaged tiny policy) or a policy folder.
    policy: str = "expert"
    # Replace the policy's VPM with this VPM folder (e.g. a post-trained one); None keeps the policy's own.
    vpm: str | None = None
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
    # Episodes whose static-camera video is written to videos/ (the first ones of the first batch).
    record: int = 2
    # Seeds the VPM's x_T and the AGM's noise (learned policies), the random policy and the expert noise.
    policy_seed: int = 0
    # Expert action noise (std of the MetaWorld xyz action); 0 is the clean reference.
    expert_noise: float = 0.0


def make_controller(cfg: MetaWorldEvaluateConfig, n: int, policy: Any = None, encoder: Any = None) -> Any:
    from vampo.envs.metaworld.rollout import ExpertController, policy_controller
    from vampo.eval.closed_loop import RandomController

    if cfg.policy == "expert":
        return ExpertController(n, noise=cfg.expert_noise, seed=cfg.policy_seed)
    if cfg.policy == "random":
        return RandomController(n, seed=cfg.policy_seed)
    if encoder is None:
        from vampo.data.text import SentenceEncoder

        encoder = SentenceEncoder()
    return policy_controller(policy, n, encoder, seed=cfg.policy_seed)


def evaluate_metaworld(
    cfg: MetaWorldEvaluateConfig, out: str | Path, policy: Any = None, encoder: Any = None, progress: bool = True
) -> dict[str, Any]:
    """Run every task's episodes; writes results.json, metrics.jsonl, config.yaml and videos/ under `out`."""
    from tqdm import tqdm

    from vampo.envs.metaworld.env import MetaWorldVecEnv
    from vampo.envs.metaworld.rollout import episode_seed, run_episodes
    from vampo.envs.metaworld.tasks import resolve_tasks
    from vampo.eval.video import write_video

    tasks = resolve_tasks(cfg.tasks)
    if cfg.episodes_per_task < 1 or cfg.batch < 1 or cfg.max_steps < 1:
        raise ValueError("episodes_per_task, batch and max_steps must be >= 1")
    out = Path(out)
    runlog = RunLog(out, cfg)
    if policy is None and cfg.policy not in REFERENCE_POLICIES:
        from vampo.pipeline.evaluate import load_policy

        policy = load_policy(cfg.policy, cfg.vpm)
    jobs = [(t, e, episode_seed(cfg.seed, t, e)) for e in range(cfg.episodes_per_task) for t in tasks]
    n = min(cfg.batch, len(jobs))
    env = MetaWorldVecEnv([t for t, _, _ in jobs[:n]], cfg.image_size, cfg.gripper_size,
                          images=cfg.policy not in REFERENCE_POLICIES, static_camera=cfg.static_camera,
                          gripper_camera=cfg.gripper_camera, max_path_length=cfg.max_steps)  # fmt: skip
    ctrl = make_controller(cfg, n, policy, encoder)
    t0 = time.time()
    episodes: list[dict[str, Any]] = []
    videos: list[tuple[str, int, np.ndarray]] = []
    bar = tqdm(total=len(jobs), desc="metaworld episodes", unit="ep", disable=not progress)
    try:
        for start in range(0, len(jobs), n):
            part = jobs[start : start + n]
            eps = run_episodes(env, ctrl, [t for t, _, _ in part], [s for _, _, s in part], cfg.max_steps,
                               video=max(0, cfg.record - len(videos)))  # fmt: skip
            for (task, e, seed), ep in zip(part, eps, strict=True):
                episodes.append({"task": task, "episode": e, "seed": seed, "success": ep.success, "steps": ep.steps})
                if ep.video is not None:
                    videos.append((task, e, ep.video))
            bar.update(len(part))
    finally:
        bar.close()
        env.close()
    per_task: dict[str, dict[str, float]] = {}
    for i, task in enumerate(tasks):
        rows = [r for r in episodes if r["task"] == task]
        succ = [r for r in rows if r["success"]]
        per_task[task] = {
            "episodes": len(rows),
            "successes": len(succ),
            "success_rate": len(succ) / len(rows),
            "mean_steps_to_success": float(np.mean([r["steps"] for r in succ])) if succ else None,
        }
        runlog.log(i, task=task, success_rate=per_task[task]["success_rate"])
    mean = float(np.mean([p["success_rate"] for p in per_task.values()]))
    wall = round(time.time() - t0, 2)
    for task, e, v in videos:
        write_video(v, out / "videos" / f"{task}_{e:02d}.gif", fps=20)
    result = {
        "env": "metaworld",
        "policy": cfg.policy,
        "tasks": tasks,
        "episodes_per_task": cfg.episodes_per_task,
        "max_steps": cfg.max_steps,
        "mean_success": mean,
        "per_task": per_task,
        "wall_s": wall,
        "episodes": episodes,
    }
    (out / "results.json").write_text(json.dumps(result, indent=1))
    runlog.log(len(tasks), mean_success=mean, num_tasks=len(tasks), num_episodes=len(episodes), wall_s=wall)
    runlog.close()
    log.info("mean success %.3f over %d tasks × %d episodes (%s)", mean, len(tasks), cfg.episodes_per_task, cfg.policy)
    return result
