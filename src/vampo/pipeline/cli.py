"""`vampo demo` (the whole method end to end) and `vampo ablate` (the paper's ablations at our scale)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole pipeline (built-in benchmark or MetaWorld): post-train, retrain the AGM, evaluate, report",
        description="Presets: vampo/configs/demo_*.yaml (smoke: CI, minutes; full: the README's main job) and "
        "demo_metaworld_*.yaml for --env metaworld. Writes DIR/report.json and DIR/report.md; re-running with "
        "the same --out resumes.",
    )
    p.add_argument("--env", choices=("tabletop", "metaworld"), default="tabletop",
                   help="the built-in tabletop (default) or MetaWorld (builds its base policy first)")  # fmt: skip
    p.add_argument("--preset", default="smoke", help="smoke | full, or a YAML file (default smoke)")
    p.add_argument("--out", required=True, help="run folder (report.json, report.md, one sub-folder per stage)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="e.g. post_train.fit.steps=20")
    p.set_defaults(handler=_demo)
    p = sub.add_parser(
        "ablate",
        help="the paper's ablations at our scale (steps, GRPO vs DDPO, 1- vs 5-step SDE, latent vs pixel reward)",
        description="Presets: vampo/configs/ablate_*.yaml. Writes DIR/ablation.json and DIR/ablation.md; "
        "re-running with the same --out resumes.",
    )
    p.add_argument("--preset", default="smoke", help="smoke | full, or a YAML file (default smoke)")
    p.add_argument("--out", required=True, help="run folder (ablation.json, ablation.md, variants/, eval/)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="e.g. 'variants={ddpo: [grpo.algo=ddpo]}'")
    p.set_defaults(handler=_ablate)


def _demo(args: argparse.Namespace) -> int:
    from vampo.config import load_config

    if args.env == "metaworld":
        return _demo_metaworld(args)
    from vampo.pipeline.demo import STAGE, DemoConfig, demo

    cfg = load_config(DemoConfig, args.preset, list(args.overrides), stage=STAGE)
    report = demo(cfg, args.out)
    keys = ("name", "success_in_a_row", "avg_len", "latent_l1", "latent_cos", "avg_er", "avg_err")
    print(json.dumps({"rows": [{k: r.get(k) for k in keys} for r in report["rows"]], "wall_s": report["wall_s"]}))
    return 0


def _demo_metaworld(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.demo_metaworld import STAGE, MetaWorldDemoConfig, demo_metaworld

    cfg = load_config(MetaWorldDemoConfig, args.preset, list(args.overrides), stage=STAGE)
    report = demo_metaworld(cfg, args.out)
    keys = ("name", "mean_success", "latent_l1", "latent_cos", "action_mse", "avg_er")
    print(json.dumps({"rows": [{k: r.get(k) for k in keys} for r in report["rows"]], "wall_s": report["wall_s"]}))
    return 0


def _ablate(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.ablate import STAGE, AblateConfig, ablate

    cfg = load_config(AblateConfig, args.preset, list(args.overrides), stage=STAGE)
    table = ablate(cfg, args.out)
    keys = ("name", "latent_l1", "latent_cos", "avg_len")
    print(json.dumps({"rows": [{k: r.get(k) for k in keys} for r in table["rows"]], "wall_s": table["wall_s"]}))
    return 0
