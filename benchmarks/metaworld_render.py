"""MetaWorld rendering and stepping speed: our renderer vs gymnasium's default MuJoCo renderer at 64×64.

Ours (`vampo.envs.metaworld.render`): one shared GL context, no multisampling, no shadows/reflections, the
`corner` camera rendered upright. Baseline: `gymnasium.make("Meta-World/MT1", env_name=..., render_mode=
"rgb_array", camera_name="corner", width=64, height=64).render()` (its own context, 4× multisampling, shadows).
Also env steps/s of `MetaWorldVecEnv` without images, with both cameras, and with the scripted expert acting.
Prints one JSON object as the last line; `--quick` keeps it well under a minute.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from vampo.envs.metaworld import select_gl_backend  # noqa: E402  (chooses MUJOCO_GL before mujoco loads)
from vampo.envs.metaworld.env import MetaWorldVecEnv  # noqa: E402
from vampo.envs.metaworld.experts import MetaWorldExpert  # noqa: E402


def _fps(render, frames: int) -> float:
    """Frames per second of `render()` after one warm-up call (the GL context and the model's textures)."""
    render()
    t0 = time.perf_counter()
    for _ in range(frames):
        render()
    return frames / (time.perf_counter() - t0)


def ours_fps(task: str, frames: int, size: int) -> float:
    env = MetaWorldVecEnv([task], image_size=size, images=False)
    env.reset(seeds=[0])
    fps = _fps(env.render, frames)
    env.close()
    return fps


def gym_fps(task: str, frames: int, size: int) -> float:
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World/* ids)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("Meta-World/MT1", env_name=task, render_mode="rgb_array", camera_name="corner",
                       width=size, height=size)  # fmt: skip
        env.reset(seed=0)
        fps = _fps(env.render, frames)
        env.close()
    return fps


def steps_per_s(tasks: list[str], steps: int, images: bool, expert: bool, size: int) -> float:
    env = MetaWorldVecEnv(tasks, image_size=size, gripper_size=size // 2, images=images)
    env.reset(seeds=list(range(len(tasks))))
    rng = np.random.default_rng(0)
    pol = MetaWorldExpert()
    t0 = time.perf_counter()
    for t in range(steps):
        if t and t % 400 == 0:
            env.reset(seeds=list(range(t, t + len(tasks))))  # stay inside MetaWorld's 500-step horizon
        a = pol.act(env.tasks, env.get_state()["metaworld_obs"]) if expert else rng.uniform(-1, 1, (len(tasks), 7))
        env.step(a)
    rate = len(tasks) * steps / (time.perf_counter() - t0)
    env.close()
    return rate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer frames and steps (well under a minute)")
    p.add_argument("--task", default="pick-place-v3")
    p.add_argument("--size", type=int, default=64)
    args = p.parse_args()
    frames, gym_frames, steps = (200, 20, 300) if args.quick else (1000, 100, 2000)
    tasks = ["reach-v3", "push-v3", "door-open-v3", "window-close-v3"]
    ours = ours_fps(args.task, frames, args.size)
    base = gym_fps(args.task, gym_frames, args.size)
    rows = {
        "physics_only": steps_per_s(tasks, steps, images=False, expert=False, size=args.size),
        "expert_physics_only": steps_per_s(tasks, steps, images=False, expert=True, size=args.size),
        "with_both_cameras": steps_per_s(tasks, max(steps // 10, 20), images=True, expert=False, size=args.size),
    }
    out = {
        "benchmark": "metaworld_render",
        "gl_backend": select_gl_backend(),
        "task": args.task,
        "size": args.size,
        "ours_fps": round(ours, 1),
        "gym_default_fps": round(base, 1),
        "speedup": round(ours / base, 1),
        "env_steps_per_s": {k: round(v, 1) for k, v in rows.items()},
        "num_envs": len(tasks),
        "quick": args.quick,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
