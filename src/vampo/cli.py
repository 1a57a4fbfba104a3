"""The `vampo` command line: one thin subcommand per stage; each parses a config and calls library code.

Every concern registers its own subcommands through a `register(subparsers)` function; heavy imports
happen inside the handlers so that `vampo --help` stays fast.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from vampo import __version__
from vampo.data import cli as data_cli
from vampo.diffusion import cli as diffusion_cli
from vampo.eval import analyze_cli
from vampo.eval import cli as eval_cli
from vampo.models import cli as models_cli
from vampo.pipeline import cli as pipeline_cli
from vampo.rl import cli as rl_cli

# Each entry adds its subcommands to the parser; order is the order of `vampo --help`.
REGISTRARS = [
    diffusion_cli.register,
    data_cli.register,
    models_cli.register,
    rl_cli.register,
    eval_cli.register,
    analyze_cli.register,
    pipeline_cli.register,
]


class UserError(Exception):
    """An error caused by user input (a file, key or value); printed without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vampo",
        description="VAMPO: post-train the video prediction model of a video action model with GRPO.",
    )
    parser.add_argument("--version", action="version", version=f"vampo {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for register in REGISTRARS:
        register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    try:
        return int(args.handler(args) or 0)
    except (UserError, ValueError, FileNotFoundError, KeyError, ImportError) as err:
        # User-facing errors name the file, key or value at fault (or the package to install); no traceback
        # unless --verbose.
        if args.verbose:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"vampo {args.command}: error: {msg}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
