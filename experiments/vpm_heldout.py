"""Where does a VPM's sample error come from? Latent L1 of ODE samples, of the conditional mean and of copying.

On the same windows of a training and a held-out latent cache (future frames 1..F−1, latent space):

- `copy_first`: the first frame repeated — the "nothing moves" baseline;
- `mean_xT`: one denoiser call on pure noise, D(x_T; σ_max, c) ≈ E[x0 | c], the model's best L2 guess from the
  condition alone (no sampler involved);
- `posterior_sigma_data`: D(x0 + σ_data·ε; σ_data, c), what the model makes of a noisy view of the truth;
- `ode{n}@{σ_max}`: Euler ODE samples of n Karras steps from σ_max to the VPM's σ_min (same ε for all; a residual
  VPM starts from its first frame plus σ_max·ε, so a small σ_max is SDEdit from "nothing moves");
- `trajectory` (with `--trajectory`): along the ODE of the largest `--steps` count from the first σ_max, the L1
  of each step's denoised D on the values that stay put (|x_t − x_0| ≤ 0.02, future frames) and on those that
  move; it shows at which σ the sample gains the error its final L1 carries;
- `nearest_motion`: no model — the motion (x_t − x_0) of the training window with the same task (any task if
  none), from another episode, whose first frame is nearest in L1, added to this first frame: a sample from the
  training data's own empirical conditional, i.e. what a sampler that had memorised the demonstrations scores.

A sampler problem shows as ODE samples far worse than `mean_xT`; an under-fitted model as `mean_xT` worse than
`copy_first` on the training windows as well. Prints one JSON line.

    python benchmarks/vpm_heldout.py --latents runs/cache --heldout-latents runs/cache_val          # ≈ 2 min
    python benchmarks/vpm_heldout.py --latents runs/cache --heldout-latents runs/cache_val --quick  # ≈ 10 s
    python benchmarks/vpm_heldout.py --latents runs/cache --heldout-latents runs/cache_val --steps 20 --trajectory
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from vampo.eval.video import nearest_motion, static_moving_l1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vpm", default="shipped", help="VPM folder (diffusers layout), or 'shipped'")
    ap.add_argument("--latents", required=True, help="training latent cache (windows spread evenly over it)")
    ap.add_argument("--heldout-latents", required=True, help="held-out latent cache (its first windows)")
    ap.add_argument("--windows", type=int, default=32)
    ap.add_argument("--steps", default="5,10,20", help="comma-separated ODE step counts")
    ap.add_argument("--sigma-max", default="", help="comma-separated σ_max values (default: the VPM's own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="8 windows, 5 steps (the numbers mean little)")
    ap.add_argument("--trajectory", action="store_true", help="per-step L1 of D on static / moving values")
    args = ap.parse_args()
    if args.quick:
        args.windows, args.steps = 8, "5"
    torch.set_num_threads(args.threads)

    from vampo.data.latents import LatentDataset, collate_latents
    from vampo.diffusion import euler_sample, karras_sigmas
    from vampo.eval.video import latent_metrics
    from vampo.models.assets import load_shipped_policy
    from vampo.models.text import cond_from_batch
    from vampo.models.vpm import VideoPredictionModel

    t0 = time.time()
    vpm = load_shipped_policy().vpm if args.vpm == "shipped" else VideoPredictionModel.from_pretrained(args.vpm)
    vpm.eval()
    c = vpm.cfg.cond
    steps = [int(s) for s in args.steps.split(",")]
    sigma_maxes = [float(s) for s in args.sigma_max.split(",")] if args.sigma_max else [c.sigma_max]
    out: dict[str, dict[str, float]] = {}
    bank = LatentDataset(args.latents)
    bank_items = [bank[i] for i in range(len(bank))]
    for split, path in (("training", args.latents), ("heldout", args.heldout_latents)):
        ds = LatentDataset(path)
        n = min(args.windows, len(ds))
        # training windows spread over the cache (its first ones are a single episode); held-out ones from the start
        idx = [round(i * (len(ds) - 1) / max(n - 1, 1)) for i in range(n)] if split == "training" else list(range(n))
        items = [bank_items[i] for i in idx] if split == "training" else [ds[i] for i in idx]
        batch = collate_latents(items)
        x0 = batch["latents"].float()  # (N, F, C, h, w)
        cond = cond_from_batch(batch, vpm.text_encoder_or(), torch.device("cpu"))
        g = torch.Generator().manual_seed(args.seed)
        with torch.no_grad():
            x_T = torch.randn(x0.shape, generator=g)  # (N, F, C, h, w), scaled by each σ_max below
            preds = {"mean_xT": vpm(c.sigma_max * x_T, c.sigma_max, cond)}
            sd = vpm.pre.sigma_data
            preds["posterior_sigma_data"] = vpm(x0 + sd * torch.randn(x0.shape, generator=g), sd, cond)
            trajectory: list[dict[str, float]] = []  # one row per ODE step, then the sample (σ = 0)
            # A residual VPM denoises x − z_0, so a start below its own σ_max is z_0 + σ_max·ε (SDEdit from "nothing
            # moves"): around 0 it would be far off the clip. At its own σ_max the start is its sampler's, σ_max·ε
            # (there z_0 is lost in the noise).
            z0 = cond["first_latent"][:, None].float() if c.residual else torch.zeros(())
            for smax in sigma_maxes:
                for k in steps:
                    traced = args.trajectory and smax == sigma_maxes[0] and k == max(steps)
                    seen: list = []  # StepInfo of each step of the traced ODE
                    sigmas = karras_sigmas(k, c.sigma_min, smax)
                    hook = seen.append if traced else None
                    start = z0 if smax < c.sigma_max else 0.0
                    sample = euler_sample(vpm, start + smax * x_T, sigmas, cond, callback=hook)
                    preds[f"ode{k}@{smax:g}"] = sample
                    for info in seen:
                        trajectory.append({"sigma": round(float(info.sigma), 4), **static_moving_l1(info.denoised, x0)})
                    if traced:
                        trajectory.append({"sigma": 0.0, **static_moving_l1(sample, x0)})
        preds["nearest_motion"] = nearest_motion(items, bank_items, same_split=split == "training")
        m = latent_metrics(preds, x0)  # future frames 1..F−1, plus copy_first_frame
        row = {"windows": n, "copy_first": round(m.pop("copy_first_frame")["l1"], 5)}
        row.update({name: round(v["l1"], 5) for name, v in m.items()})
        if trajectory:
            row["copy_first_static_moving"] = static_moving_l1(x0[:, :1].expand_as(x0), x0)
            row["trajectory"] = trajectory
        out[split] = row
    print(json.dumps({"benchmark": "vpm_heldout", "vpm": args.vpm, **out, "wall_s": round(time.time() - t0, 1)}))


if __name__ == "__main__":
    main()
