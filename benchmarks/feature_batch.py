"""Cost per clip of the VPM's first step (and the VAE encode) against the batch, with and without slicing.

A closed-loop policy call runs the VPM's first step on 2 cameras × the envs that need a chunk. On a CPU the cost per
clip grows with the batch once the activations outgrow the caches; `VideoActionPolicy.cpu_clips_per_call` slices
the UNet's batch for that reason. This measures, for each number of envs in `--envs`: milliseconds per env of
`encode_observation` and of `features` in one call (`clips_per_call` 0) and sliced at each of `--slices`. Prints one
JSON line.

    python benchmarks/feature_batch.py [--policy shipped:suite] [--envs 4 8 16 32 64] [--slices 8 16 32]
"""

from __future__ import annotations

import argparse
import json
import time
from functools import partial

import numpy as np
import torch


def _per_env_ms(fn, n_envs: int, min_s: float) -> float:
    """Mean wall per env of `fn()` in ms: after one warm-up call, calls for `min_s` seconds (at least 2)."""
    fn()
    t, calls = time.perf_counter(), 0
    while calls < 2 or time.perf_counter() - t < min_s:
        fn()
        calls += 1
    return round((time.perf_counter() - t) / calls / n_envs * 1000, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="shipped:suite", help="shipped, shipped:suite or a policy folder")
    ap.add_argument("--envs", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--slices", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--min-s", type=float, default=3.0, help="seconds of calls per measurement")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from vampo.pipeline.evaluate import load_policy

    policy = load_policy(args.policy)
    size = 64  # the tabletop's camera frames; the VAE resizes to its own input size
    rows = []
    for n in args.envs:
        rng = np.random.default_rng(0)
        obs = {cam: rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for cam in policy.cfg.cameras}
        with torch.no_grad():
            first = policy.encode_observation(obs)
            text, _ = policy.text(rng.standard_normal((n, policy.vpm.cfg.cond.text_dim)).astype(np.float32))
            vae = partial(policy.encode_observation, obs)
            row = {"envs": n, "clips": n * len(first), "vae_ms": _per_env_ms(vae, n, args.min_s)}
            for clips in [0, *args.slices]:
                policy.cpu_clips_per_call = clips
                vpm = partial(policy.features, first, text, torch.Generator().manual_seed(0))
                row[f"vpm_ms_slice{clips}"] = _per_env_ms(vpm, n, args.min_s)
        rows.append(row)
    print(json.dumps({"policy": args.policy, "threads": args.threads, "per_env_ms": rows}))


if __name__ == "__main__":
    main()
