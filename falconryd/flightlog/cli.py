"""`falconryd log list|info|metrics|export FLIGHT` and `falconryd plot FLIGHT`.

FLIGHT is a path, a file name in the flight-log directory, or an index from
`falconryd log list` (1 = the oldest flight, -1 the newest); the directory is
`--dir`, else `daemon.flightlog_dir` of `--config`, else the default.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

from falconryd.config import Config, load_config
from falconryd.flightlog.reader import FlightLog, load_log


def _directory(args: argparse.Namespace) -> Path:
    if getattr(args, "dir", None):
        return Path(args.dir)
    cfg = load_config(args.config) if getattr(args, "config", None) else Config()
    return Path(cfg.daemon.flightlog_dir)


def _flight(args: argparse.Namespace) -> Path:
    """The flight log `args.file` names (path, name or index; LogError when none)."""
    from falconryd.flightlog.catalog import resolve

    return resolve(args.file, _directory(args))


def export_csv(log: FlightLog, out_dir: str | Path) -> list[Path]:
    """One CSV per channel (`/mocap/bodies` → `mocap_bodies.csv`), flattened columns."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, ch in sorted(log.channels.items()):
        cols = ch.columns()
        path = out / ((name.strip("/").replace("/", "_") or "root") + ".csv")
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for row in zip(*cols.values(), strict=True):
                w.writerow("" if x is None else x for x in row)
        written.append(path)
    return written


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def format_metrics(m: dict[str, Any]) -> str:
    """The metrics as an aligned two-column table."""
    lines = []
    width = max(len(k) for k in m)
    for k, v in m.items():
        if k == "violations":
            lines.append(f"{k:<{width}}  {len(v)}")
            for x in v[:20]:
                lines.append(f"{'':<{width}}    {x['kind']} at t={x['t']} s, value {x['value']}")
            if len(v) > 20:
                lines.append(f"{'':<{width}}    … {len(v) - 20} more")
        else:
            lines.append(f"{k:<{width}}  {_fmt(v)}")
    return "\n".join(lines)


def _metrics(args: argparse.Namespace) -> int:
    from falconryd.flightlog.metrics import compute_metrics

    path = _flight(args)
    log = load_log(path)
    m = compute_metrics(log)
    if args.json:
        print(json.dumps(m))
    else:
        print(format_metrics(m))
    if log.truncated:
        print(
            f"note: {path} ends early ({log.problem}); metrics cover what was recorded",
            file=sys.stderr,
        )
    return 0


def _export(args: argparse.Namespace) -> int:
    log = load_log(_flight(args))
    for p in export_csv(log, args.csv):
        print(p)
    return 0


def _info(args: argparse.Namespace) -> int:
    log = load_log(_flight(args))
    span = log.t_range
    print(
        f"{log.path}: {sum(len(c) for c in log.channels.values())} messages"
        + (f", t = {span[0]:.3f} … {span[1]:.3f} s" if span else "")
    )
    for name, ch in sorted(log.channels.items()):
        rate = (len(ch) - 1) / (ch.t[-1] - ch.t[0]) if len(ch) > 1 and ch.t[-1] > ch.t[0] else 0
        print(f"  {name:<22} {len(ch):>7} messages  {rate:7.1f} Hz")
    run = log.run
    if run:
        keys = ("scenario", "seed", "planner", "backend")
        print("  run: " + ", ".join(f"{k}={run.get(k)}" for k in keys if k in run))
    if log.truncated:
        print(f"  truncated: {log.problem}")
    return 0


def _recover(args: argparse.Namespace) -> int:
    from falconryd.flightlog.recover import recover

    src = Path(args.file)
    out = Path(args.out) if args.out else src.with_name(src.stem + ".recovered.mcap")
    r = recover(src, out)
    ended = f"the source was torn ({r.torn})" if r.torn else "the source ended cleanly"
    print(f"{r.path}: {r.messages} messages recovered; {ended}")
    return 0


def _plot(args: argparse.Namespace) -> int:
    from falconryd.flightlog.plots import plot_log

    path = _flight(args)
    out = args.out or str(path.with_suffix("")) + "-plots"
    for p in plot_log(path, out):
        print(p)
    return 0


def _list(args: argparse.Namespace) -> int:
    from falconryd.flightlog.catalog import format_table, list_logs

    d = Path(args.directory) if args.directory else _directory(args)
    entries = list_logs(d, idle=args.all)
    if args.json:
        print(json.dumps([e.as_dict() for e in entries]))
    elif not entries:
        print(f"no flight logs in {d}")
    else:
        print(format_table(entries))
    return 0


_FLIGHT_HELP = "flight log: a path, a file name in the directory, or an index from `log list`"


def _add_flight(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FLIGHT", help=_FLIGHT_HELP)
    p.add_argument("--dir", metavar="DIR", help="flight-log directory (default from the config)")
    p.add_argument("--config", metavar="FILE", help="read daemon.flightlog_dir from this file")


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    lg = sub.add_parser("log", help="flight log tools (MCAP)")
    lsub = lg.add_subparsers(dest="log_command", metavar="ACTION")
    lsub.required = True
    ls = lsub.add_parser("list", help="the flights of a flight-log directory, with outcomes")
    ls.add_argument("directory", nargs="?", metavar="DIR", help="default: daemon.flightlog_dir")
    ls.add_argument("--config", metavar="FILE", help="read daemon.flightlog_dir from this file")
    ls.add_argument("--all", action="store_true", help="the idle logs between flights too")
    ls.add_argument("--json", action="store_true", help="one JSON array of the entries")
    ls.set_defaults(func=_list)
    m = lsub.add_parser("metrics", help="the metrics of a flight log (docs/metrics.md)")
    _add_flight(m)
    m.add_argument("--json", action="store_true", help="one JSON object with the metric keys")
    m.set_defaults(func=_metrics)
    e = lsub.add_parser("export", help="export a flight log as one CSV per channel")
    _add_flight(e)
    e.add_argument("--csv", required=True, metavar="DIR", help="directory for the CSV files")
    e.set_defaults(func=_export)
    i = lsub.add_parser("info", help="channels, message counts and rates of a flight log")
    _add_flight(i)
    i.set_defaults(func=_info)
    r = lsub.add_parser(
        "recover", help="rewrite a torn or unfinished flight log as a finished MCAP file"
    )
    r.add_argument("file", help="flight log (.mcap)")
    r.add_argument("--out", metavar="FILE", help="output (default: FILE.recovered.mcap)")
    r.set_defaults(func=_recover)
    p = sub.add_parser("plot", help="the paper's figures from a flight log (needs matplotlib)")
    _add_flight(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default: FILE-plots/)")
    p.set_defaults(func=_plot)
