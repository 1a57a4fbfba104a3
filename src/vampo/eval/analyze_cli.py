"""`vampo analyze er`: effective rank of J = ∂a/∂v of the AGM at evaluation states (paper Table 2)."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("analyze", help="analyses of trained policies (er: vision–action coupling)")
    asub = p.add_subparsers(dest="analyze_command", metavar="SUBCOMMAND", required=True)
    e = asub.add_parser(
        "er",
        help="effective rank of J = ∂a/∂v at evaluation states, per policy (Avg ER, Avg ERR, entropy ER)",
        description="Presets: vampo/configs/analyze_er_*.yaml. 'policies={base: shipped, post: PATH}' (each "
        "value shipped or a policy folder), 'vpm={post: VPM_PATH}', states=N, projection_dim=P, latents=PATH "
        "(states from a latent cache instead of the built-in env's evaluation chains).",
    )
    e.add_argument("--preset", default="smoke", help="smoke | full, or a YAML file (default smoke)")
    e.add_argument("--out", required=True, help="run folder (er.json, er_spectrum.png, metrics.jsonl, config.yaml)")
    e.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="e.g. 'policies={base: shipped, post: PATH}' states=64"
    )
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(handler=_er)


def _er(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.analyze import STAGE, SUMMARY_KEYS, AnalyzeERConfig, analyze_er

    cfg = load_config(AnalyzeERConfig, args.preset, list(args.overrides), stage=STAGE)
    res = analyze_er(cfg, args.out, progress=not args.no_progress)
    print(json.dumps({name: {k: r[k] for k in SUMMARY_KEYS} for name, r in res.items()}))
    return 0
