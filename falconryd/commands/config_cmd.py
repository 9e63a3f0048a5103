"""`falconryd check-config FILE` and `falconryd config defaults`."""

from __future__ import annotations

import argparse
import sys

from falconryd.config import load_config, render_markdown, render_yaml
from falconryd.errors import ConfigError


def _check(args: argparse.Namespace) -> int:
    try:
        load_config(args.file)
    except ConfigError as exc:
        print(f"{exc.source}: {len(exc.problems)} problem(s)", file=sys.stderr)
        for p in exc.problems:
            print(f"  {p}", file=sys.stderr)
        return 2  # as `falconryd run` exits on a bad file (docs/operator.md)
    print("OK")
    return 0


def _defaults(args: argparse.Namespace) -> int:
    sys.stdout.write(render_yaml())
    return 0


def _reference(args: argparse.Namespace) -> int:
    sys.stdout.write(render_markdown())
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("check-config", help="validate a configuration file")
    p.add_argument("file", help="YAML file, e.g. etc/falconryd.yaml")
    p.set_defaults(func=_check)
    c = sub.add_parser("config", help="configuration tools")
    csub = c.add_subparsers(dest="config_command", metavar="ACTION")
    csub.required = True
    d = csub.add_parser("defaults", help="print the commented default configuration")
    d.set_defaults(func=_defaults)
    r = csub.add_parser("reference", help="print the configuration reference (Markdown)")
    r.set_defaults(func=_reference)
