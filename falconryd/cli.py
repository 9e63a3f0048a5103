"""The `falconryd` command line.

Subcommands live with their features: each module in COMMAND_MODULES has
`register(subparsers)` that adds its parsers, each with `func(args) -> int`.
User mistakes (bad config, daemon not running, bad arguments) end with one
clear line on stderr and a non-zero exit, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from falconryd import __version__
from falconryd.errors import FalconrydError

COMMAND_MODULES = [
    "falconryd.commands.config_cmd",
    "falconryd.commands.service_cmd",
    "falconryd.commands.session_cmd",
    "falconryd.console",
    "falconryd.flightlog.cli",
    "falconryd.mocap.cli",
    "falconryd.sim.cli",
    "falconryd.sim.battery",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="falconryd",
        description="Palm landing of a flapping-wing drone: service, tools and simulator.",
    )
    parser.add_argument("--version", action="version", version=f"falconryd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except FalconrydError as exc:
        print(f"falconryd: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # `falconryd ... | head`: the reader left; say nothing more, as coreutils do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    raise SystemExit(main())
