"""Real CALVIN (calvin_env, PyBullet) speed: reset, physics, cameras, and batch > 1 in worker processes.

Needs calvin_env (docs/calvin.md). Scene D, CALVIN's first evaluation start state, random relative actions. Prints
one JSON object as the last line: the env's build and reset time, steps/s without cameras (physics and IK only),
with both cameras (static 200×200 + gripper 84×84), each camera's frame rate alone, the same with PyBullet's EGL
plugin when it loads, and steps/s of N envs in N worker processes against one env, measured in the same run
(`batch_speedup` = aggregate steps/s of N workers / steps/s of one in-process env; bounded by the cores).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402


def _start() -> dict[str, np.ndarray]:
    from vampo.envs.calvin import calvin_sequences

    _, state, _ = calvin_sequences(1)[0]
    return state


def _rate(env, steps: int, rng: np.random.Generator) -> float:
    n = env.num_envs
    actions = rng.uniform(-1, 1, (steps, n, 7)).astype(np.float32)
    env.step(actions[0])
    t0 = time.perf_counter()
    for t in range(steps):
        env.step(actions[t])
    return n * steps / (time.perf_counter() - t0)


def measure(use_egl: bool, steps: int) -> dict[str, float]:
    """Build / reset time, steps/s with and without cameras, each camera's frames/s, for one in-process env."""
    from vampo.envs.calvin import make_calvin_env

    t0 = time.perf_counter()
    env = make_calvin_env(None, 1, scene="D", use_egl=use_egl, processes=False, cameras_on=True)
    build = time.perf_counter() - t0
    state = {k: v[None] for k, v in _start().items()}
    try:
        t0 = time.perf_counter()
        env.reset(states=state)
        reset = time.perf_counter() - t0
        rng = np.random.default_rng(0)
        out = {"build_s": build, "reset_s": reset, "steps_per_s_cameras": _rate(env, steps, rng)}
        for cam in env.envs[0].env.cameras:
            cam.render()
            t0 = time.perf_counter()
            for _ in range(steps):
                cam.render()
            out[f"fps_{cam.name}"] = steps / (time.perf_counter() - t0)
        env.cameras_on = False
        env.reset(states=state)
        out["steps_per_s_no_cameras"] = _rate(env, steps * 5, rng)
        return {k: round(v, 3) for k, v in out.items()}
    finally:
        env.close()


def measure_batch(n: int, steps: int, cameras: bool) -> dict[str, float]:
    """Aggregate steps/s of n envs in n worker processes vs one env in this process (same run)."""
    from vampo.envs.calvin import make_calvin_env

    state = _start()
    rates = {}
    for label, k, procs in (("one_env", 1, False), (f"{n}_workers", n, True)):
        env = make_calvin_env(None, k, scene="D", processes=procs, cameras_on=cameras)
        try:
            env.reset(states={key: np.repeat(v[None], k, axis=0) for key, v in state.items()})
            rates[label] = _rate(env, steps, np.random.default_rng(0))
        finally:
            env.close()
    rates["batch_speedup"] = rates[f"{n}_workers"] / rates["one_env"]
    return {k: round(v, 3) for k, v in rates.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer steps (well under a minute on 2 cores)")
    ap.add_argument("--batch", type=int, default=2, help="worker processes for the batch measurement")
    ap.add_argument("--egl-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    steps = 20 if args.quick else 60
    if args.egl_child:  # in its own process: a failing EGL plugin may take the process down
        print(json.dumps(measure(True, steps)))
        return
    result: dict = {"tinyrenderer": measure(False, steps)}
    child = subprocess.run([sys.executable, __file__, "--egl-child"] + (["--quick"] if args.quick else []),
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    lines = [ln for ln in child.stdout.splitlines() if ln.startswith("{")]
    result["egl"] = json.loads(lines[-1]) if child.returncode == 0 and lines else {
        "error": f"exit {child.returncode}: {child.stderr.strip().splitlines()[-1:] or ''}"}
    result["batch_no_cameras"] = measure_batch(args.batch, steps * 5, cameras=False)
    result["batch_cameras"] = measure_batch(args.batch, steps, cameras=True)
    result["cores"] = os.cpu_count()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
