"""Tiny-preset VPM pretraining throughput (steps/s, clips/s) and peak memory on CPU, per torch thread count.

    python benchmarks/pretrain_throughput.py [--quick] [--batch 8] [--threads 1 2]

One AdamW step = L_video (EDM-weighted denoising loss, SVD ln σ ~ N(0.7, 1.6²)) on a (B, F, 4, 16, 16)
latent batch + backward + update, exactly what `vampo pretrain-vpm` runs. Speeds of different thread counts
are compared as a ratio measured in the same run. Prints one JSON object as the last line.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from vampo.diffusion import SVD_VPRED, denoising_loss
from vampo.models.presets import TINY_VPM
from vampo.models.vpm import VideoPredictionModel


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def measure(threads: int, batch: int, frames: int, warmup: int, steps: int) -> dict[str, float]:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    vpm = VideoPredictionModel.from_config(TINY_VPM, with_vae=False)
    opt = torch.optim.AdamW(vpm.unet.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(batch, frames, 4, 16, 16, generator=g)
    cond = {"first_latent": x0[:, 0], "text": torch.randn(batch, 1, 384, generator=g)}

    def step() -> None:
        loss = denoising_loss(vpm, x0, cond, SVD_VPRED, generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(warmup):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    dt = time.perf_counter() - t0
    return {"threads": threads, "s_per_step": dt / steps, "steps_per_s": steps / dt, "clips_per_s": batch * steps / dt}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="2 warm-up + 3 timed steps per thread count")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--frames", type=int, default=TINY_VPM.unet.num_frames)
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    warmup, steps = (2, 3) if args.quick else (5, 30)
    rss0 = _rss_mb()
    rows = [measure(t, args.batch, args.frames, warmup, steps) for t in args.threads]
    for r in rows:
        print(f"threads={r['threads']}: {r['s_per_step']:.3f} s/step, {r['clips_per_s']:.1f} clips/s")
    n_params = sum(p.numel() for p in VideoPredictionModel.from_config(TINY_VPM, with_vae=False).unet.parameters())
    out = {
        "benchmark": "pretrain_throughput",
        "preset": "tiny",
        "unet_params": n_params,
        "batch": args.batch,
        "frames": args.frames,
        "latent": [4, 16, 16],
        "timed_steps": steps,
        "rows": rows,
        "speedup_vs_first": [rows[0]["s_per_step"] / r["s_per_step"] for r in rows],
        "peak_rss_mb": _rss_mb(),
        "rss_before_mb": rss0,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
