"""`falconryd run` (the service) and its control CLI: start, stop, land, estop, reset, status.

Every subcommand takes `--socket PATH` (default: `daemon.control_socket` of
`--config FILE`, else /run/falconryd/control.sock). A daemon that is not
running gives one line on stderr and exit 1; a refused command likewise.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from falconryd.config import Config, load_config, replace
from falconryd.control import ControlError, request

FLIGHT_COMMANDS = {
    "start": "take off and begin the interaction",
    "stop": "fly back to the takeoff point, land and disarm",
    "land": "land where it is now",
    "estop": "cut the motors NOW (latched until `reset`)",
    "reset": "clear a latched emergency stop (back to idle, disarmed)",
}


def _socket(args: argparse.Namespace) -> str:
    if args.socket:
        return str(args.socket)
    cfg = load_config(args.config) if args.config else Config()
    return cfg.daemon.control_socket


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", metavar="PATH", help="control socket (default from the config)")
    p.add_argument("--config", metavar="FILE", help="read daemon.control_socket from this file")


# ---------------------------------------------------------------------- run


def _run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)  # before the heavy imports: a bad file fails fast
    if args.socket:
        cfg = replace(cfg, **{"daemon.control_socket": args.socket})
    from falconryd.daemon import run_daemon
    from falconryd.logs import setup_logging

    setup_logging(cfg.daemon.log_level)
    return run_daemon(cfg)


# ---------------------------------------------------------------------- client


def _call(path: str, cmd: str, **extra: Any) -> dict[str, Any] | None:
    """The daemon's response, or None after printing one line (not running, refused)."""
    try:
        resp = request(path, cmd, **extra)
    except ControlError as exc:
        print(f"falconryd: {exc}", file=sys.stderr)
        return None
    if not resp.get("ok"):
        print(f"falconryd: {cmd} refused: {resp.get('error', 'no reason given')}", file=sys.stderr)
        return None
    return resp


def _flight(args: argparse.Namespace) -> int:
    resp = _call(_socket(args), args.command)
    if resp is None:
        return 1
    r = resp.get("result") or {}
    if args.json:
        print(json.dumps(r))
    elif isinstance(r, dict) and "state" in r:
        print(f"{args.command}: {r.get('prev', '?')} → {r['state']}")
    else:
        print(f"{args.command}: ok")
    return 0


def _user_set(args: argparse.Namespace) -> int:
    if args.arm_length is None and args.height is None:
        print("falconryd: user set: give --arm-length and/or --height", file=sys.stderr)
        return 2
    extra = {"arm_length_m": args.arm_length, "height_m": args.height}
    resp = _call(_socket(args), "user_set", **{k: v for k, v in extra.items() if v is not None})
    if resp is None:
        return 1
    u = (resp.get("result") or {}).get("user") or {}
    if args.json:
        print(json.dumps(u))
    else:
        print(
            f"user: arm {_fmt(u.get('arm_length_m'), 'm', 3)}, "
            f"height {_fmt(u.get('height_m'), 'm')} "
            f"(elbow {_fmt(u.get('elbow_height_m'), 'm')}, eye {_fmt(u.get('eye_height_m'), 'm')})"
        )
    return 0


def _metres(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres, got {text!r}") from None
    if not (x > 0 and x < 10):
        raise argparse.ArgumentTypeError(f"expected a length in metres, got {text!r}")
    return x


def _fmt(x: Any, unit: str = "", digits: int = 2) -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{digits}f}{(' ' + unit) if unit else ''}"
    return f"{x}{(' ' + unit) if unit else ''}"


def render_status(st: dict[str, Any]) -> str:
    """A readable table of a `status` result."""
    lines = []

    def row(key: str, value: str) -> None:
        lines.append(f"{key:<14}{value}")

    dist = st.get("distances") or {}
    row(
        "state",
        f"{st.get('state')}  (planner {st.get('planner')}, failsafe {st.get('failsafe')}, "
        f"domain {_fmt(st.get('domain'))})",
    )
    row(
        "gesture",
        f"{_fmt(st.get('gesture'))}   d {_fmt(dist.get('d_hand_m'), 'm')}   "
        f"r {_fmt(dist.get('r_drone_chest_m'), 'm')}   "
        f"drone–palm {_fmt(dist.get('drone_palm_m'), 'm')}",
    )
    link = st.get("link") or {}
    health = "healthy" if link.get("healthy") else "NOT healthy"
    row(
        "link",
        f"{'connected' if link.get('connected') else 'disconnected'}, {health}, "
        f"age {_fmt(link.get('age_s'), 's', 3)}, vehicle {_fmt(link.get('vehicle'))}, "
        f"battery {_fmt(link.get('battery_v'), 'V')}",
    )
    bat = st.get("battery") or {}
    if bat:
        below = bat.get("below_low_s")
        row(
            "battery",
            f"{_fmt(bat.get('level'))}, filtered {_fmt(bat.get('filtered_v'), 'V')}"
            + (f", below low for {below:.1f} s: no new approach" if below is not None else ""),
        )
    mocap = st.get("mocap") or {}
    row(
        "mocap",
        f"{_fmt(mocap.get('state'))}, frame age {_fmt(mocap.get('frame_age_s'), 's', 3)}, "
        f"latency {_fmt(mocap.get('latency_s'), 's', 4)}, frames {_fmt(mocap.get('frames'))}",
    )
    for role, b in (st.get("bodies") or {}).items():
        trust = "trusted" if b.get("trusted") else "untrusted"
        row(
            f"  {role}",
            f"id {_fmt(b.get('id'))} ({b.get('ref')})  {_fmt(b.get('rate_hz'), 'Hz', 1)}  "
            f"age {_fmt(b.get('age_s'), 's', 3)}  {trust}",
        )
    u = st.get("user") or {}
    row(
        "user",
        f"arm {_fmt(u.get('arm_length_m'), 'm', 3)}, height {_fmt(u.get('height_m'), 'm')} "
        f"(elbow {_fmt(u.get('elbow_height_m'), 'm')}, eye {_fmt(u.get('eye_height_m'), 'm')}; "
        f"{u.get('source', 'config')})",
    )
    row("last fault", f"{_fmt(st.get('last_fault'))}   interventions {st.get('interventions')}"
        + (f"   NEEDS RESET: {st['needs_reset']}" if st.get("needs_reset") else ""))  # fmt: skip
    pf = st.get("preflight") or {}
    if pf:
        failed = pf.get("failed") or []
        row("preflight", "all checks pass" if pf.get("passed") else "✗ " + ", ".join(failed))
    timing = {k: v for k, v in (st.get("timing") or {}).items() if not k.endswith("_max_s")}
    loop = (st.get("daemon") or {}).get("loop") or {}
    if timing or loop.get("stalls"):
        row("timing", ", ".join(f"{k} {v}" for k, v in timing.items())
            + f"   worst stall {_fmt(loop.get('max_stall_s'), 's', 3)}")  # fmt: skip
    d = st.get("daemon") or {}
    tick = d.get("tick") or {}
    ready = "ready" if d.get("ready") else "waiting for " + ", ".join(d.get("waiting_for") or [])
    row(
        "daemon",
        f"{ready}, pid {d.get('pid')}, uptime {_fmt(d.get('uptime_s'), 's', 1)}, "
        f"ticks {tick.get('ticks', 0)} (overruns {tick.get('overruns', 0)})"
        + (f", STOPPING: {d['stopping']}" if d.get("stopping") else ""),
    )
    if d.get("flight_log_error"):
        row("flight log", f"LOST: {d['flight_log_error']} ({d.get('flight_log_lost', 0)} lost)")
    elif "flight_log" in d:
        kind = d.get("flight_log_kind")
        trial = f", trial {d['flight_log_trial']}" if d.get("flight_log_trial") else ""
        row("flight log", str(d.get("flight_log")) + (f"  ({kind}{trial})" if kind else ""))
    sess = d.get("session")
    if sess and sess.get("open"):
        row("session", f"{sess.get('participant')} ({sess.get('condition')}), "
            f"{sess.get('trials')} trial(s) so far  [{sess.get('id')}]")  # fmt: skip
    return "\n".join(lines)


def _status(args: argparse.Namespace) -> int:
    try:
        return _status_loop(args)
    except KeyboardInterrupt:  # Ctrl-C ends --watch: a normal end
        return 0 if args.watch is not None else 130


def _status_loop(args: argparse.Namespace) -> int:
    path = _socket(args)
    while True:
        resp = _call(path, "status")
        if resp is None:
            return 1
        result = resp.get("result") or {}
        if args.json:
            print(json.dumps(result), flush=True)
        else:
            if args.watch is not None and sys.stdout.isatty():
                sys.stdout.write("\x1b[H\x1b[2J")  # clear the screen between refreshes
            print(render_status(result), flush=True)
        if args.watch is None:
            return 0
        time.sleep(args.watch)
        if not args.json and not sys.stdout.isatty():
            print(flush=True)


def _preflight(args: argparse.Namespace) -> int:
    """The pre-flight checklist: exit 0 when every check passes, 1 when not, 2 without a daemon."""
    from falconryd.preflight import render

    try:
        resp = request(_socket(args), "preflight")
    except ControlError as exc:
        print(f"falconryd: {exc}", file=sys.stderr)
        return 2
    if not resp.get("ok"):
        print(f"falconryd: preflight refused: {resp.get('error', 'no reason given')}",
              file=sys.stderr)  # fmt: skip
        return 2
    result = resp.get("result") or {}
    print(json.dumps(result) if args.json else render(result))
    return 0 if result.get("passed") else 1


def _positive(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not x > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return x


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    r = sub.add_parser("run", help="run the service (systemd: Type=notify)")
    r.add_argument("--config", metavar="FILE", help="configuration file (default: built-in)")
    r.add_argument("--socket", metavar="PATH", help="override daemon.control_socket")
    r.set_defaults(func=_run)
    for name, help_text in FLIGHT_COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        _add_common(p)
        p.add_argument("--json", action="store_true", help="print the daemon's reply as JSON")
        p.set_defaults(func=_flight)
    u = sub.add_parser("user", help="the current user (participant): arm length and height")
    usub = u.add_subparsers(dest="user_command", metavar="ACTION")
    usub.required = True
    us = usub.add_parser("set", help="set the user's arm length and/or height (only while idle)")
    _add_common(us)
    us.add_argument("--arm-length", type=_metres, metavar="M", help="chest to palm, arm stretched")
    us.add_argument("--height", type=_metres, metavar="M", help="standing height")
    us.add_argument("--json", action="store_true", help="print the user as JSON")
    us.set_defaults(func=_user_set)
    pf = sub.add_parser(
        "preflight", help="the pre-flight checklist (exit 0: ready to fly, 1: not, 2: no daemon)"
    )
    _add_common(pf)
    pf.add_argument("--json", action="store_true", help="the checklist as one JSON object")
    pf.set_defaults(func=_preflight)
    s = sub.add_parser("status", help="flight state, gesture, distances, link and mocap health")
    _add_common(s)
    s.add_argument("--json", action="store_true", help="one JSON object (per refresh)")
    s.add_argument(
        "--watch",
        nargs="?",
        const=1.0,
        type=_positive,
        metavar="SECONDS",
        help="refresh every SECONDS (default 1) until Ctrl-C",
    )
    s.set_defaults(func=_status)
