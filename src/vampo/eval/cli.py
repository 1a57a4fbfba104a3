"""`vampo evaluate` (closed-loop chains) and `vampo analyze er` (vision–action coupling)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="closed-loop evaluation: CALVIN's chain protocol on the built-in benchmark, or MetaWorld success",
        description="Presets: vampo/configs/evaluate_*.yaml (tabletop), evaluate_metaworld_*.yaml (--env metaworld). "
        "policy=shipped|expert|random|PATH, vpm=PATH.",
    )
    envs = ("tabletop", "metaworld", "calvin")
    p.add_argument("--env", choices=envs, default="tabletop", help="benchmark (default tabletop; calvin: real CALVIN)")
    p.add_argument("--preset", default="smoke", help="smoke | full (metaworld: mt50 too) or a YAML file")
    p.add_argument("--out", required=True, help="run folder (results.json, metrics.jsonl, config.yaml, videos/)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="e.g. policy=expert num_chains=200")
    p.set_defaults(handler=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    from vampo.config import load_config

    if args.env == "metaworld":
        from vampo.pipeline.evaluate_metaworld import STAGE, MetaWorldEvaluateConfig, evaluate_metaworld

        cfg = load_config(MetaWorldEvaluateConfig, args.preset, list(args.overrides), stage=STAGE)
        res = evaluate_metaworld(cfg, args.out)
        per_task = {t: v["success_rate"] for t, v in res["per_task"].items()}
        print(json.dumps({"policy": res["policy"], "mean_success": res["mean_success"], "per_task": per_task,
                          "episodes_per_task": res["episodes_per_task"]}))  # fmt: skip
        return 0
    if args.env == "calvin":
        from vampo.pipeline.evaluate_calvin import STAGE, CalvinEvaluateConfig, evaluate_calvin

        cfg = load_config(CalvinEvaluateConfig, args.preset, list(args.overrides), stage=STAGE)
        res = evaluate_calvin(cfg, args.out)
        print(json.dumps({k: res[k] for k in ("policy", "success_in_a_row", "avg_len", "avg_len_ci95", "num_chains")}))
        return 0
    from vampo.pipeline.evaluate import STAGE, EvaluateConfig, evaluate

    cfg = load_config(EvaluateConfig, args.preset, list(args.overrides), stage=STAGE)
    res = evaluate(cfg, args.out)
    print(json.dumps({k: res[k] for k in ("policy", "success_in_a_row", "avg_len", "avg_len_ci95", "num_chains")}))
    return 0
