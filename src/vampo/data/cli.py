"""`vampo data generate` and `vampo data check`."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="generate or check datasets in the CALVIN layout")
    dsub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)

    g = dsub.add_parser(
        "generate",
        help="record expert demonstrations (tabletop task chains, or MetaWorld tasks) in the CALVIN layout",
    )
    g.add_argument("--out", required=True, help="dataset root; the split is written to OUT/SPLIT")
    g.add_argument("--env", choices=("tabletop", "metaworld"), default="tabletop", help="benchmark (default tabletop)")
    g.add_argument("--split", default="training", help="split folder name (default training)")
    g.add_argument("--scenes", nargs="+", default=None, help="tabletop scene variants (default A B C)")
    g.add_argument("--tasks", default=None, help="metaworld: mt10 | mt50 | name,name,... (default mt10)")
    g.add_argument("--episodes", type=int, default=32,
                   help="episodes to record (default 32): tabletop chains; metaworld successful runs, round-robin "
                        "over the tasks")  # fmt: skip
    g.add_argument("--chain-len", type=int, default=None, help="tabletop: subtasks per chain (default 5)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--image-size", type=int, default=64, help="static camera size (default 64; CALVIN 200)")
    g.add_argument("--gripper-size", type=int, default=32, help="gripper camera size (default 32; CALVIN 84)")
    g.add_argument("--max-steps", type=int, default=None,
                   help="step budget per subtask (tabletop, 360) or per episode (metaworld, 500)")  # fmt: skip
    g.add_argument("--batch", type=int, default=None, help="episodes executed together (tabletop 16, metaworld 10)")
    g.add_argument("--noise", type=float, default=0.1, help="expert action noise (default 0.1)")
    g.add_argument("--paraphrases", choices=("train", "eval"), default=None,
                   help="tabletop instruction set (default train)")  # fmt: skip
    g.add_argument("--overwrite", action="store_true", help="replace an existing split folder")
    g.add_argument("--resume", action="store_true", help="continue an interrupted run with the same settings")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.set_defaults(handler=_generate)

    c = dsub.add_parser("check", help="validate a split folder and print a JSON summary")
    c.add_argument("path", help="split folder (the one holding ep_start_end_ids.npy)")
    c.add_argument("--every", type=int, default=1, help="open every N-th frame only (default: all)")
    c.set_defaults(handler=_check)


_TABLETOP_ONLY = {"scenes": "--scenes", "chain_len": "--chain-len", "paraphrases": "--paraphrases"}


def _generate(args: argparse.Namespace) -> int:
    from vampo.data import generate as gen

    if args.env == "metaworld":
        given = [flag for key, flag in _TABLETOP_ONLY.items() if getattr(args, key) is not None]
        if given:
            raise ValueError(f"{', '.join(given)}: tabletop option(s), not used with --env metaworld")
        cfg = gen.MetaWorldGenerateConfig(
            tasks=gen.resolve_tasks(args.tasks or "mt10"), split=args.split, episodes=args.episodes, seed=args.seed,
            image_size=args.image_size, gripper_size=args.gripper_size, max_steps=args.max_steps or 500,
            batch=args.batch or 10, noise=args.noise,
        )  # fmt: skip
        run = gen.generate_metaworld_split
    else:
        if args.tasks is not None:
            raise ValueError("--tasks: a metaworld option (use --env metaworld)")
        cfg = gen.GenerateConfig(
            scenes=list(args.scenes or ["A", "B", "C"]), split=args.split, episodes=args.episodes,
            chain_len=args.chain_len or 5, seed=args.seed, image_size=args.image_size, gripper_size=args.gripper_size,
            max_steps=args.max_steps or 360, batch=args.batch or 16, noise=args.noise,
            paraphrases=args.paraphrases or "train",
        )  # fmt: skip
        run = gen.generate_split
    summary = run(args.out, cfg, progress=not args.no_progress, overwrite=args.overwrite, resume=args.resume)
    print(json.dumps(summary))
    return 0


def _check(args: argparse.Namespace) -> int:
    from vampo.data.check import check_split

    print(json.dumps(check_split(args.path, every=args.every)))
    return 0
