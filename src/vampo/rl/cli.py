"""`vampo post-train`: GRPO post-training of the VPM (config preset + key=value overrides; torchrun-ready)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "post-train",
        help="GRPO post-training of the VPM (paper Algorithm 1, group-shared first step)",
        description="GRPO post-training of the video prediction model. Multi-process: "
        "torchrun --standalone --nproc_per_node N -m vampo post-train ...",
    )
    p.add_argument("--preset", default="smoke", help="smoke | full | svd, or a YAML file (default smoke)")
    p.add_argument("--out", required=True, help="run folder (config.yaml, metrics.jsonl, checkpoint/, plots)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    p.add_argument(
        "--no-share-first-step",
        action="store_true",
        help="recompute the first step per sample (the reference code's way; same loss, G× slower)",
    )
    p.add_argument("--vpm", help="diffusers-layout VPM checkpoint folder (sets policy=PATH)")
    p.add_argument("--latents", help="latent cache folder of training windows (sets latents=PATH)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. grpo.group_size=4")
    p.set_defaults(handler=_post_train)


def _post_train(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.post_train import STAGE, PostTrainConfig, post_train

    overrides = list(args.overrides)
    if args.no_share_first_step:
        overrides.append("grpo.share_first_step=false")
    if args.vpm:
        overrides.append(f"policy={args.vpm}")
    if args.latents:
        overrides.append(f"latents={args.latents}")
    cfg = load_config(PostTrainConfig, args.preset, overrides, stage=STAGE)
    summary = post_train(cfg, args.out, resume=args.resume)
    if summary:
        print(json.dumps(summary))
    return 0
