"""`vampo encode | train-vae | pretrain-vpm | train-agm`: the model stages (config preset + key=value overrides).

Heavy imports happen inside the handlers so that `vampo --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def _add(sub: argparse._SubParsersAction, name: str, stage: str, help_: str, handler) -> None:
    p = sub.add_parser(name, help=help_, description=f"{help_}. Presets: vampo/configs/{stage}_*.yaml.")
    p.add_argument("--preset", default="smoke", help="smoke | full | svd/vpp, or a YAML file (default smoke)")
    p.add_argument("--out", required=True, help="run folder (config.yaml, metrics.jsonl, checkpoint/, outputs)")
    p.add_argument("--resume", action="store_true", help="continue the run (or the latent cache) in OUT")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. loop.steps=100")
    p.set_defaults(handler=handler)


def register(sub: argparse._SubParsersAction) -> None:
    _add(sub, "encode", "encode", "encode a CALVIN-layout split into a latent cache", _encode)
    _add(sub, "train-vae", "train_vae", "train the tiny VAE on benchmark frames", _train_vae)
    _add(sub, "pretrain-vpm", "pretrain_vpm", "pretrain the VPM with L_video (EDM weighting, text dropout)", _pretrain)
    _add(sub, "train-agm", "train_agm", "train Video Former + AGM on first-step features of a frozen VPM", _train_agm)


def _print(result: Any) -> int:
    print(json.dumps(result if isinstance(result, dict) else {"out": str(result)}))
    return 0


def _encode(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.encode import STAGE, EncodeConfig, encode

    cfg = load_config(EncodeConfig, args.preset, list(args.overrides), stage=STAGE)
    return _print(encode(cfg, args.out, resume=args.resume))


def _train_vae(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.train_vae import STAGE, TrainVAEConfig, train_vae

    cfg = load_config(TrainVAEConfig, args.preset, list(args.overrides), stage=STAGE)
    return _print(train_vae(cfg, args.out, resume=args.resume))


def _pretrain(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.pretrain_vpm import STAGE, PretrainVPMConfig, pretrain_vpm

    cfg = load_config(PretrainVPMConfig, args.preset, list(args.overrides), stage=STAGE)
    return _print(pretrain_vpm(cfg, args.out, resume=args.resume))


def _train_agm(args: argparse.Namespace) -> int:
    from vampo.config import load_config
    from vampo.pipeline.train_agm import STAGE, TrainAGMConfig, train_agm

    cfg = load_config(TrainAGMConfig, args.preset, list(args.overrides), stage=STAGE)
    return _print(train_agm(cfg, args.out, resume=args.resume))
