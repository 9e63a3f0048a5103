"""`falconryd session start|end|status|summary`: a study day's participants, conditions, trials.

`start` and `end` are control-socket commands of the running daemon (refused
while flying, one line on stderr when refused); every flight in between is a
numbered trial whose log carries participant, condition and trial. `summary`
reads the flight logs themselves (no daemon needed) and writes one tidy CSV
row per trial.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path
from typing import Any

from falconryd.commands.service_cmd import _add_common, _call, _fmt, _metres, _socket
from falconryd.config import Config, load_config
from falconryd.flightlog.session import (
    STATE_FILE,
    SUMMARY_COLUMNS,
    SessionError,
    check_label,
    summary_rows,
)


def _describe(s: dict[str, Any] | None) -> str:
    if not s:
        return "no session"
    state = "open" if s.get("open") else f"ended {s.get('ended_utc')}"
    user = ""
    if s.get("arm_length_m") is not None or s.get("height_m") is not None:
        user = (f", arm {_fmt(s.get('arm_length_m'), 'm', 3)}, "
                f"height {_fmt(s.get('height_m'), 'm')}")  # fmt: skip
    return (
        f"session {s.get('id')}: participant {s.get('participant')}, condition "
        f"{s.get('condition')}{user}; {s.get('trials')} trial(s); {state}"
    )


def _start(args: argparse.Namespace) -> int:
    try:
        check_label("participant", args.participant)
        check_label("condition", args.condition)
    except SessionError as exc:
        print(f"falconryd: session start: {exc}", file=sys.stderr)
        return 2
    extra: dict[str, Any] = {"participant": args.participant, "condition": args.condition}
    if args.arm_length is not None:
        extra["arm_length_m"] = args.arm_length
    if args.height is not None:
        extra["height_m"] = args.height
    resp = _call(_socket(args), "session_start", **extra)
    if resp is None:
        return 1
    r = resp.get("result") or {}
    print(json.dumps(r) if args.json else _describe(r.get("session")))
    return 0


def _end(args: argparse.Namespace) -> int:
    resp = _call(_socket(args), "session_end")
    if resp is None:
        return 1
    r = resp.get("result") or {}
    print(json.dumps(r) if args.json else _describe(r.get("session")))
    return 0


def _status(args: argparse.Namespace) -> int:
    resp = _call(_socket(args), "session")
    if resp is None:
        return 1
    r = resp.get("result") or {}
    print(json.dumps(r) if args.json else _describe(r.get("session")))
    return 0


def _flightlog_dir(args: argparse.Namespace) -> Path:
    cfg = load_config(args.config) if args.config else Config()
    return Path(cfg.daemon.flightlog_dir)


def _summary(args: argparse.Namespace) -> int:
    from falconryd.flightlog.catalog import list_logs
    from falconryd.flightlog.reader import LogError

    directory = Path(args.dir) if args.dir else _flightlog_dir(args)
    wanted = args.session
    if wanted is None and args.dir is None:
        # Neither: the current (or last) session of the daemon's directory.
        state = directory / STATE_FILE
        try:
            wanted = json.loads(state.read_text(encoding="utf-8"))["id"]
        except (OSError, ValueError, KeyError, TypeError):
            why = f"no session in {directory} ({STATE_FILE} missing or unreadable)"
            print(f"falconryd: session summary: {why}; give --session ID or a DIR",
                  file=sys.stderr)  # fmt: skip
            return 2
    try:
        entries = [e for e in list_logs(directory) if e.session is not None]
    except LogError as exc:
        print(f"falconryd: session summary: {exc}", file=sys.stderr)
        return 2
    if wanted is not None:
        entries = [e for e in entries if (e.session or {}).get("session") == wanted]
        if not entries:
            print(f"falconryd: session summary: no trials of session {wanted!r} in {directory}",
                  file=sys.stderr)  # fmt: skip
            return 2
    rows = summary_rows(entries)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: "" if v is None else v for k, v in row.items()})
    if args.csv is None:
        sys.stdout.write(buf.getvalue())
        return 0
    try:
        Path(args.csv).write_text(buf.getvalue(), encoding="utf-8")
    except OSError as exc:
        print(f"falconryd: session summary: cannot write {args.csv}: {exc}", file=sys.stderr)
        return 2
    sessions = sorted({str(r["session"]) for r in rows})
    print(f"{args.csv}: {len(rows)} trial(s) of {', '.join(sessions)}")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    s = sub.add_parser("session", help="study sessions: participant, condition, numbered trials")
    ssub = s.add_subparsers(dest="session_command", metavar="ACTION")
    ssub.required = True
    st = ssub.add_parser("start", help="begin a session (the daemon must be idle)")
    _add_common(st)
    st.add_argument("--participant", required=True, metavar="ID", help="e.g. P07")
    st.add_argument("--condition", required=True, metavar="NAME", help="e.g. smooth")
    st.add_argument("--arm-length", type=_metres, metavar="M", help="chest to palm, arm stretched")
    st.add_argument("--height", type=_metres, metavar="M", help="standing height")
    st.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    st.set_defaults(func=_start)
    en = ssub.add_parser("end", help="end the open session (not while flying)")
    _add_common(en)
    en.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    en.set_defaults(func=_end)
    ss = ssub.add_parser("status", help="the open (or last) session")
    _add_common(ss)
    ss.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
    ss.set_defaults(func=_status)
    su = ssub.add_parser(
        "summary", help="one CSV row per trial (outcome, time to land, stop distance, ...)"
    )
    su.add_argument(
        "dir", nargs="?", metavar="DIR",
        help="flight-log directory: every session's trials in it (default: the config's "
             "daemon.flightlog_dir, its current or last session)",
    )  # fmt: skip
    su.add_argument("--session", metavar="ID", help="only this session's trials")
    su.add_argument("--config", metavar="FILE", help="read daemon.flightlog_dir from this file")
    su.add_argument("--csv", metavar="FILE", help="write the CSV here (default: stdout)")
    su.set_defaults(func=_summary)
