"""How far does a change of a head's weights as small as a retrain's move the closed loop on its own?

Writes a policy folder: the heads (Video Former + AGM) of `--base` with, per tensor, a random Gaussian direction
scaled to the norm of that tensor's change from `--base` to `--like` (a retrained policy), so that the perturbation
has the retrain's size and none of its direction. Evaluate both with `vampo evaluate` on the same chains and noise:
their paired difference is what a change of that size does by chance. Prints one JSON line (the relative change of
both, ‖Δθ‖ / ‖θ‖ over the heads).

    python experiments/weight_noise.py --base shipped:suite --like runs/demo/agm/policy --out runs/noisy/policy
"""

from __future__ import annotations

import argparse
import json

import torch


def main() -> None:
    from vampo.models.assets import policy_dir
    from vampo.models.policy import VideoActionPolicy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="shipped:suite", help="shipped, shipped:suite or a policy folder")
    ap.add_argument("--like", required=True, help="a policy folder whose change from --base sets each tensor's step")
    ap.add_argument("--out", required=True, help="the perturbed policy folder to write")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    base = VideoActionPolicy.from_pretrained(policy_dir(args.base, "--base"))
    like = VideoActionPolicy.from_pretrained(policy_dir(args.like, "--like")).state_dict()
    g = torch.Generator().manual_seed(args.seed)
    sq = {"like": 0.0, "noise": 0.0, "weights": 0.0}
    with torch.no_grad():
        for name, p in base.named_parameters():
            if not name.startswith(("video_former.", "agm.")):
                continue  # the frozen VPM and text encoder are not what a retrain changes
            if name not in like or like[name].shape != p.shape:
                raise ValueError(f"--like {args.like}: no tensor {name} of shape {tuple(p.shape)}")
            step = like[name].to(p.dtype) - p
            eps = torch.randn(p.shape, generator=g, dtype=p.dtype)
            noise = eps * (step.norm() / eps.norm())
            sq["like"] += float(step.norm()) ** 2
            sq["noise"] += float(noise.norm()) ** 2
            sq["weights"] += float(p.norm()) ** 2
            p += noise
    base.save_pretrained(args.out, save_vpm=True)
    rel = {k: (sq[k] / sq["weights"]) ** 0.5 for k in ("like", "noise")}
    print(json.dumps({"base": args.base, "like": args.like, "out": args.out, "seed": args.seed,
                      "relative_change_like": round(rel["like"], 6), "relative_change_noise": round(rel["noise"], 6)}))


if __name__ == "__main__":
    main()
