"""Tabletop env throughput: env steps per second (physics + 64×64 static + 32×32 gripper rendering).

Runs `TabletopVecEnv` with random actions on the calling process (pin it to one core with `taskset -c 0`;
numpy threads are limited to 1 here). Prints one JSON object as the last line, with `steps_per_s` for the
largest batch and a row per batch size; the physics-only rate (no images) and the rate with the scripted
experts acting (fixtures moving, expert time included) are measured in the same run.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from vampo.envs.tabletop import SCENES, TASKS, TabletopExpert, TabletopVecEnv, start_state_for_task  # noqa: E402


def measure(num_envs: int, steps: int, image_size: int, gripper_size: int, render: bool, seed: int = 0) -> float:
    env = TabletopVecEnv(num_envs, ["A", "B", "C", "D"] * (num_envs // 4) + ["A"] * (num_envs % 4),
                         image_size=image_size, gripper_size=gripper_size, render=render)  # fmt: skip
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps, num_envs, 7)).astype(np.float32)
    env.step(actions[0])  # warm-up (background images are built on first render)
    t0 = time.perf_counter()
    for t in range(steps):
        env.step(actions[t])
    return num_envs * steps / (time.perf_counter() - t0)


def measure_expert(num_envs: int, steps: int, image_size: int, gripper_size: int, seed: int = 0) -> float:
    """Steps/s with the scripted experts acting (fixtures move, so the fixture layer is redrawn), expert included."""
    rng = np.random.default_rng(seed)
    scenes = [sorted(SCENES)[i % 4] for i in range(num_envs)]
    tasks = [TASKS[i % len(TASKS)] for i in range(num_envs)]
    states = [start_state_for_task(t, s, rng) for t, s in zip(tasks, scenes, strict=True)]
    env = TabletopVecEnv(num_envs, scenes, image_size=image_size, gripper_size=gripper_size)
    env.reset(states={k: np.stack([st[k] for st in states]) for k in ("robot_obs", "scene_obs")})
    expert = TabletopExpert(env.layout, rng=rng)
    expert.begin(env.get_state(), tasks)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(expert.act(env.get_state()))
    return num_envs * steps / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="fewer steps (well under a minute)")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--gripper-size", type=int, default=32)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 16, 64, 256])
    args = p.parse_args()
    total = 20_000 if args.quick else 200_000
    rows = []
    for n in args.batch:
        steps = max(20, min(total // n, total // 10))
        rows.append(
            {
                "num_envs": n,
                "steps": steps,
                "steps_per_s": round(measure(n, steps, args.image_size, args.gripper_size, True)),
            }
        )
        print(json.dumps(rows[-1]))
    n = max(args.batch)
    physics_only = measure(n, max(20, total // n), args.image_size, args.gripper_size, False)
    expert = measure_expert(n, max(20, total // n // 2), args.image_size, args.gripper_size)
    best = rows[-1]
    print(json.dumps({
        "benchmark": "env_throughput", "image_size": args.image_size, "gripper_size": args.gripper_size,
        "num_envs": best["num_envs"], "steps_per_s": best["steps_per_s"],
        "physics_only_steps_per_s": round(physics_only), "expert_steps_per_s": round(expert),
        "render_cost_ratio": round(physics_only / best["steps_per_s"], 2),
        "rows": rows, "cpu_affinity": sorted(os.sched_getaffinity(0)),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
