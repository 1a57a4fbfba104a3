"""Where does a trained AGM's held-out action error come from: its estimate of the mean chunk, or its sampling?

A deterministic expert gives one chunk per observation, so a perfect head's samples all equal it. This splits a
policy's held-out MSE (sampled 10-step chunks against the expert's) into the error of the mean of its samples
(bias²) and the spread of its samples around that mean (variance), and scores the one-step estimate D(σ_max·ε;
σ_max) — the head's conditional-mean regression, the part an MLP probe (experiments/feature_probe.py) also fits.
`--sigma-max` / `--steps` score other samplers of the same head (a row each). Features are extracted from
`--heldout-latents` (kept in `--cache F` for the next policy on the same VPM) or read from a `--cache` file.

    python experiments/agm_error.py --policy runs/fx_agm/policy --heldout-latents runs/fx_cache_val \
        --cache runs/heldout_feats.pt --sigma-max 80 5 --steps 10 5 1

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from vampo.data.latents import open_latents
from vampo.eval.controller import FEATURE_DTYPES
from vampo.models.policy import VideoActionPolicy
from vampo.pipeline.train_agm import extract_features


@torch.no_grad()
def error_split(policy: VideoActionPolicy, fc, samples: int, seed: int, batch: int = 256) -> dict[str, float]:
    """MSE of sampled chunks, bias² of their mean, their variance, and the one-step D(σ_max) MSE, per element."""
    agm = policy.agm
    s_max = float(agm.sigmas()[0])
    mse, bias2, var, one, first = [], [], [], [], []
    for i in range(0, fc.tokens.shape[0], batch):
        j = slice(i, i + batch)
        cond = policy.agm_cond(fc.tokens[j].float(), fc.goal[j], None if fc.proprio is None else fc.proprio[j])
        y = fc.actions[j].float()
        g = torch.Generator().manual_seed(seed * 7919 + i)
        draws = torch.stack([agm.sample(cond, g) for _ in range(samples)])  # (S, b, K, 7)
        mean = draws.mean(0)
        mse.append(((draws - y) ** 2).mean((0, 2, 3)))
        bias2.append(((mean - y) ** 2).mean((1, 2)))
        var.append(draws.var(0, unbiased=True).mean((1, 2)))
        first.append(((draws[:, :, 0] - y[:, 0]) ** 2).mean((0, 2)))
        a_t = s_max * torch.randn(y.shape, generator=g)
        ctx = {"context": agm.net.encode(cond)}
        one.append(((agm(a_t, torch.full((y.shape[0],), s_max), ctx).clamp(-1, 1) - y) ** 2).mean((1, 2)))
    cat = {k: torch.cat(v) for k, v in dict(mse=mse, bias2=bias2, var=var, one=one, first=first).items()}
    n = cat["mse"].shape[0]

    def ci(v: torch.Tensor) -> list[float]:
        h = 1.96 * float(v.std()) / n**0.5
        return [round(float(v.mean()) - h, 5), round(float(v.mean()) + h, 5)]

    return {
        "mse_sampled": round(float(cat["mse"].mean()), 5), "mse_sampled_ci": ci(cat["mse"]),
        "bias2_of_sample_mean": round(float(cat["bias2"].mean()), 5),
        "sample_variance": round(float(cat["var"].mean()), 5),
        "mse_one_step_sigma_max": round(float(cat["one"].mean()), 5), "mse_one_step_ci": ci(cat["one"]),
        "mse_first_action": round(float(cat["first"].mean()), 5),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policy", required=True, help="policy folder (its vpm/ gives the features unless --cache)")
    ap.add_argument("--heldout-latents", help="held-out latent cache to extract features from")
    ap.add_argument("--cache", help="a .pt file of held-out features: read when present, else extracted and kept "
                    "there (a feature_probe.py --cache file's held-out half is read too)")  # fmt: skip
    ap.add_argument("--feature-dtype", default="fp32", choices=sorted(FEATURE_DTYPES),
                    help="the VPM's dtype when features are extracted (as train-agm / evaluate feature_dtype)")
    ap.add_argument("--samples", type=int, default=4, help="sampled chunks per window")
    ap.add_argument("--sigma-max", type=float, nargs="+", help="sampler σ_max values to score (default: the policy's)")
    ap.add_argument("--steps", type=int, nargs="+", help="sampler step counts to score (default: the policy's)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not (args.cache or args.heldout_latents):
        ap.error("give --cache or --heldout-latents")
    if args.samples < 2:
        ap.error(f"--samples must be >= 2 (the variance needs two draws), got {args.samples}")
    torch.set_num_threads(args.threads)
    t0 = time.time()
    policy = VideoActionPolicy.from_pretrained(args.policy).eval()
    if args.cache and Path(args.cache).is_file():
        fc = torch.load(args.cache, weights_only=False)
        fc = fc[1] if isinstance(fc, tuple) else fc  # feature_probe.py keeps (training, held-out)
    elif args.heldout_latents:
        dv = open_latents(args.heldout_latents, "agm_error")
        fc = extract_features(policy, dv, list(range(len(dv))), 64, args.seed,
                              autocast=FEATURE_DTYPES[args.feature_dtype])  # fmt: skip
        if args.cache:
            torch.save(fc, args.cache)
    else:
        ap.error(f"--cache: no such file: {args.cache} (give --heldout-latents to extract it)")
    cfg = policy.agm.cfg
    rows = []
    for s_max in args.sigma_max or [cfg.sigma_max]:
        for n in args.steps or [cfg.num_steps]:
            policy.agm.cfg = replace(cfg, sigma_max=s_max, num_steps=n)  # the sampler reads these at each call
            rows.append({"sigma_max": s_max, "steps": n, **error_split(policy, fc, args.samples, args.seed)})
    print(json.dumps({"experiment": "agm_error", "policy": args.policy, "heldout_windows": int(fc.tokens.shape[0]),
                      "samples": args.samples, "rows": rows, "wall_s": round(time.time() - t0, 1)}))  # fmt: skip


if __name__ == "__main__":
    main()
