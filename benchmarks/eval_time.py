"""Where the closed-loop evaluation's time goes: `vampo evaluate`'s loop on the demo suite, split by part.

Runs the tabletop chains of `env.suite=fixtures` (scenes A–D) with a policy (default `shipped:suite`)
through the same factory `vampo evaluate` uses, with timers wrapped around the parts of one policy
call — the VAE encode of both cameras, the VPM's first step, the Video Former, the AGM's sampler — and around the
env's physics and rendering. Prints one JSON line: wall seconds in all and per part, policy calls, env steps.

    python benchmarks/eval_time.py --chains 100 --batch 100 [--policy DIR] [--feature-dtype bf16] [--clips-per-call 0]
        [--no-hold] [--quick]
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from typing import Any

import torch


def _timed(owner: Any, name: str, totals: dict[str, float], counts: dict[str, int], label: str) -> None:
    """Replace `owner.name` by a wrapper adding its wall time to totals[label] and a call to counts[label]."""
    orig = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return orig(*args, **kwargs)
        finally:
            totals[label] += time.perf_counter() - t
            counts[label] += 1

    setattr(owner, name, wrapper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default="shipped:suite", help="shipped, shipped:suite or a policy folder")
    ap.add_argument("--chains", type=int, default=100)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--feature-dtype", default="fp32", choices=["fp32", "bf16"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--chain-len", type=int, default=5)
    ap.add_argument("--max-steps", type=int, default=360, help="per subtask (CALVIN: 360)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--clips-per-call", type=int, default=None,
                    help="VideoActionPolicy.cpu_clips_per_call (0: one UNet call per batch)")  # fmt: skip
    ap.add_argument("--no-hold", action="store_true",
                    help="env.hold=false: each chain re-plans at the step its chunk runs out (calls for a few envs)")
    ap.add_argument("--quick", action="store_true", help="4 one-subtask chains of 40 steps (well under a minute)")
    args = ap.parse_args()
    if args.quick:
        args.chains, args.batch, args.chain_len, args.max_steps = 4, 4, 1, 40
    torch.set_num_threads(args.threads)

    from vampo.envs.tabletop import physics, render
    from vampo.envs.tabletop.environment import ENV, TabletopEval
    from vampo.models.agm import ActionGenerationModel
    from vampo.models.policy import VideoActionPolicy
    from vampo.pipeline.evaluate import load_policy, policy_factory

    totals: dict[str, float] = defaultdict(float)
    counts: dict[str, int] = defaultdict(int)
    _timed(VideoActionPolicy, "predict_actions", totals, counts, "policy_call")
    _timed(VideoActionPolicy, "encode_observation", totals, counts, "vae_encode")
    _timed(VideoActionPolicy, "features", totals, counts, "vpm_first_step")
    _timed(VideoActionPolicy, "agm_cond", totals, counts, "video_former")  # the Video Former of the features
    _timed(ActionGenerationModel, "sample", totals, counts, "agm_sampler")
    _timed(physics, "step", totals, counts, "physics")
    _timed(render.Renderer, "render", totals, counts, "render")

    policy = load_policy(args.policy)
    if args.clips_per_call is not None:
        policy.cpu_clips_per_call = args.clips_per_call
    from vampo.data.text import SentenceEncoder

    factory = policy_factory(policy, SentenceEncoder(), args.seed, feature_dtype=args.feature_dtype)
    settings = TabletopEval(suite="fixtures", scenes=["A", "B", "C", "D"], num_chains=args.chains, batch=args.batch,
                            chain_len=args.chain_len, max_steps=args.max_steps, hold=not args.no_hold)  # fmt: skip
    t0 = time.perf_counter()
    outcome = ENV.evaluate(settings, factory, seed=args.seed, record=0, progress=False)
    wall = time.perf_counter() - t0
    parts = {k: round(v, 2) for k, v in sorted(totals.items())}
    chain_steps = sum(sum(c["steps"]) for c in outcome.units)
    accounted = totals["policy_call"] + totals["physics"] + totals["render"]
    print(json.dumps({
        "policy": args.policy, "chains": args.chains, "batch": args.batch, "feature_dtype": args.feature_dtype,
        "threads": args.threads, "clips_per_call": policy.cpu_clips_per_call, "hold": settings.hold,
        "wall_s": round(wall, 2), "parts_s": parts,
        "rest_s": round(wall - accounted, 2), "policy_calls": counts["policy_call"], "env_steps": counts["physics"],
        "avg_len": outcome.summary["avg_len"],
        # the chains' own steps (env_steps counts the batch's steps, held and ended envs included): per chain step,
        # the cost of runs whose chains differ is comparable
        "chain_steps": chain_steps, "ms_per_chain_step": round(wall / chain_steps * 1000, 2),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
