"""The `vampo` command line: every subcommand is registered in `COMMANDS` below, and each is thin — it parses a
config (preset YAML + `key=value` overrides) and calls one function of `vampo.pipeline` (or `vampo.data`).

Nothing in the package imports this module (it sits on top of every layer). The stages' code is imported inside
the handlers, so that `vampo --help` stays fast. Every expected failure — a bad file, key or value, a run folder
that cannot be used, non-finite training — ends in one line naming what is at fault and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence

from vampo import __version__
from vampo.cli.commands import COMMANDS, Command


class UserError(Exception):
    """An error caused by user input (a file, key or value); printed without a traceback."""


def build_parser(commands: Sequence[Command] = COMMANDS) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vampo",
        description="VAMPO: post-train the video prediction model of a video action model with GRPO.",
    )
    parser.add_argument("--version", action="version", version=f"vampo {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging, and tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    groups: dict[str, argparse._SubParsersAction] = {}
    for cmd in commands:
        if cmd.group is None:
            target = sub
        else:
            if cmd.group not in groups:
                g = sub.add_parser(cmd.group, help=cmd.group_help)
                groups[cmd.group] = g.add_subparsers(dest=f"{cmd.group}_command", metavar="SUBCOMMAND", required=True)
            target = groups[cmd.group]
        p = target.add_parser(cmd.name, help=cmd.help, description=cmd.description or cmd.help)
        cmd.add_arguments(p)
        p.set_defaults(handler=cmd.run)
    return parser


def _expected_errors() -> tuple[type[BaseException], ...]:
    from vampo.config import ConfigError

    return (UserError, ConfigError, ValueError, FileNotFoundError, KeyError, ImportError, OSError, FloatingPointError)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    # key=value overrides may come anywhere (also after options): argparse leaves late ones over as unknown
    args, extra = parser.parse_known_args(argv)
    if extra:
        if hasattr(args, "overrides") and all("=" in e and not e.startswith("-") for e in extra):
            args.overrides = [*args.overrides, *extra]
        else:
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not args.verbose:  # bitsandbytes (imported by diffusers when installed) looks for optional hub kernels and
        # warns, offline, on every command; nothing in it concerns the run
        for name in ("kernels", "bitsandbytes.backends.cpu.ops"):
            logging.getLogger(name).setLevel(logging.ERROR)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    try:
        result = args.handler(args)
    except _expected_errors() as err:
        if args.verbose:
            raise
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        if isinstance(err, OSError) and not isinstance(err, FileNotFoundError) and err.filename:
            msg = f"{err.filename}: {err.strerror or err}"
        print(f"vampo {args.command}: error: {msg}", file=sys.stderr)
        return 2
    if isinstance(result, int):
        return result
    if result is not None:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
