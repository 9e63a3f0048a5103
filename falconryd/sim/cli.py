"""`falconryd world`, `falconryd sim`, `falconryd scenarios` and `falconryd compare`."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import textwrap
from pathlib import Path

from falconryd.sim.scenarios import Scenario, list_scenarios, load_scenario


def _scenario(args: argparse.Namespace) -> Scenario:
    if getattr(args, "scenario_file", None):
        return load_scenario(Path(args.scenario_file))
    return load_scenario(args.scenario)


def _version(text: str) -> tuple[int, int]:
    try:
        major, minor = (int(x) for x in text.split("."))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected M.m such as 4.1, got {text!r}") from None
    return major, minor


def _port(text: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port {p} is outside 0..65535")
    return p


def _int_at_least(lo: int, what: str):
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if n < lo:
            raise argparse.ArgumentTypeError(f"expected {what}, got {n}")
        return n

    return parse


_positive_int = _int_at_least(1, "a whole number ≥ 1")
_nonnegative_int = _int_at_least(0, "a whole number ≥ 0")


def _duration(text: str) -> float:
    try:
        d = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not d >= 0:  # also rejects nan
        raise argparse.ArgumentTypeError(f"duration {text} must be ≥ 0 (0: until stopped)")
    return d


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--scenario", default="palm-landing", help="built-in scenario (see `falconryd scenarios`)"
    )
    g.add_argument("--scenario-file", metavar="FILE", help="a scenario YAML file")
    p.add_argument("--seed", type=int, default=0, help="randomisation and noise seed (default 0)")


# ------------------------------------------------------------------ world


def _world(args: argparse.Namespace) -> int:
    from falconryd.radio.mavlink_codec import read_signing_key
    from falconryd.sim.world_process import WorldOptions, run_world

    key = read_signing_key(args.mavlink_signing_key) if args.mavlink_signing_key else None
    opts = WorldOptions(
        host=args.host,
        natnet_port=args.natnet_port,
        crtp_port=args.crtp_port,
        mavlink_port=args.mavlink_port,
        multicast=args.multicast,
        natnet_version=args.natnet_version,
        up_axis=args.up_axis,
        rate_hz=args.rate_hz,
        truth_log=Path(args.truth_log) if args.truth_log else None,
        duration_s=args.duration,
        mavlink_signing_key=key,
        hold=args.hold,
    )
    return run_world(_scenario(args), args.seed, opts)


# ------------------------------------------------------------------ sim


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a share in [0, 1], got {text!r}")
    return v


def _seconds(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not 0.0 <= v <= 60.0:
        raise argparse.ArgumentTypeError(f"expected seconds in [0, 60], got {text!r}")
    return v


def _sim(args: argparse.Namespace) -> int:
    from falconryd.sim.runner import run_lockstep_cli, run_realtime_cli

    if args.lockstep:
        return run_lockstep_cli(args, _scenario(args))
    return run_realtime_cli(args, _scenario(args))


def _scenarios(args: argparse.Namespace) -> int:
    rows = []
    for name in list_scenarios():
        sc = load_scenario(name)
        rows.append({"name": name, "duration_s": sc.duration_s, "description": sc.description})
    if args.json:
        print(json.dumps(rows))
        return 0
    width = max(len(r["name"]) for r in rows)
    # Wrapped to the terminal, never cut: a description is the scenario's expectation.
    columns = max(shutil.get_terminal_size((100, 24)).columns, width + 30)
    for r in rows:
        desc = " ".join(str(r["description"]).split())
        lines = textwrap.wrap(desc, columns - width - 2, break_on_hyphens=False) or [""]
        print(f"{r['name']:<{width}}  {lines[0]}")
        for more in lines[1:]:
            print(f"{'':<{width}}  {more}")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from falconryd.sim.compare import run_compare_cli

    return run_compare_cli(args)


def register(sub: argparse._SubParsersAction) -> None:
    w = sub.add_parser(
        "world", help="run the simulated room (fake Motive + CRTP and MAVLink drone) in real time"
    )
    _add_scenario_args(w)
    w.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    w.add_argument("--natnet-port", type=_port, default=1510, help="Motive command port (1510)")
    w.add_argument("--crtp-port", type=_port, default=19850, help="Crazyflie CRTP/UDP port")
    w.add_argument("--mavlink-port", type=_port, default=14560, help="MAVLink/UDP port")
    w.add_argument("--multicast", action="store_true", help="stream multicast (else unicast)")
    w.add_argument("--natnet-version", type=_version, default=(4, 1), help="NatNet M.m (4.1)")
    w.add_argument("--up-axis", choices=("y", "z"), default="y", help="Motive up axis (y)")
    w.add_argument("--rate-hz", type=float, default=120.0, help="mocap frame rate (120)")
    w.add_argument("--truth-log", metavar="FILE", help="also record the true state (MCAP)")
    w.add_argument(
        "--hold", action="store_true",
        help="serve at scenario time 0 until SIGUSR1 starts the scenario (prints its t0)",
    )  # fmt: skip
    w.add_argument(
        "--duration", type=_duration, metavar="S",
        help="quit after S s of world time (default: the scenario's + 30 s; 0: until stopped)",
    )  # fmt: skip
    w.add_argument(
        "--mavlink-signing-key",
        metavar="FILE",
        help="the MAVLink vehicle signs with, and requires, this key (64 hex digits, as "
        "radio.signing_key_file)",
    )
    w.set_defaults(func=_world)

    s = sub.add_parser(
        "sim", help="the simulated palm landing: world + real daemon, driven as an operator would"
    )
    _add_scenario_args(s)
    s.add_argument("--backend", choices=("crazyradio", "mavlink"), default="crazyradio")
    s.add_argument("--planner", choices=("smooth", "paper"), default="smooth")
    s.add_argument("--lockstep", action="store_true", help="one process on simulated time (fast)")
    s.add_argument("--json", action="store_true", help="print one JSON object with the metrics")
    s.add_argument("--out", metavar="DIR", help="where to keep the flight log and plots")
    s.add_argument("--no-plots", action="store_true", help="skip rendering the plots")
    s.add_argument("--quiet", action="store_true", help="no live progress")
    s.add_argument(
        "--live",
        action="store_true",
        help="serve the flight live to Foxglove (ws://127.0.0.1:PORT; lockstep runs paced to "
        "real time); needs the live extra",
    )
    s.add_argument("--live-port", type=_port, default=8765, help="live view port (8765)")
    s.add_argument(
        "--mavlink-signing-key",
        metavar="FILE",
        help="real time, mavlink backend: world and daemon sign the link with this key",
    )
    stress = s.add_argument_group("stress (real time): a degraded radio, a stalled process")
    for flag, kind, text in (
        ("--radio-loss", _fraction, "a UDP proxy between daemon and drone loses this share"),
        ("--radio-delay", _seconds, "... and delays every datagram by this, s"),
        ("--radio-reorder", _seconds, "... plus a random 0–this s each: datagrams overtake"),
        ("--stall-daemon", _seconds, "SIGSTOP the daemon this long, 1 s into the approach"),
        ("--stall-world", _seconds, "SIGSTOP the world this long, 1 s into the approach"),
    ):
        stress.add_argument(flag, type=kind, default=0.0, metavar="X", help=text)
    stress.add_argument(
        "--radio-degrade-at",
        choices=("start", "approach"),
        default="start",
        help="when the radio degrades: at the scenario's start (the default: a bad link refuses "
        "the take-off), or 1 s into the approach (a link going bad in flight)",
    )
    s.set_defaults(func=_sim)

    sc = sub.add_parser("scenarios", help="list the built-in scenarios")
    sc.add_argument("--json", action="store_true")
    sc.set_defaults(func=_scenarios)

    c = sub.add_parser(
        "compare", help="paper vs smooth planner on the same scenarios and seeds, side by side"
    )
    c.add_argument(
        "--seeds", type=_positive_int, default=50,
        help="seeds per scenario (default 50: the evaluation seeds 1000–1049)",
    )  # fmt: skip
    c.add_argument(
        "--first-seed", type=_nonnegative_int, default=1000,
        help="first seed (default 1000, the evaluation set; tune on seeds below 1000)",
    )  # fmt: skip
    c.add_argument(
        "--scenarios", default="palm-landing,stay-approach,moving-user,from-behind,turn-away",
        help="comma-separated scenario names",
    )  # fmt: skip
    c.add_argument("--backend", choices=("crazyradio", "mavlink"), default="crazyradio")
    c.add_argument("--json", action="store_true")
    c.add_argument("--write", metavar="FILE", help="write the results page (docs/results.md)")
    c.add_argument(
        "--readme", metavar="FILE",
        help="with --write: also replace the README's marked results block (README.md)",
    )  # fmt: skip
    c.set_defaults(func=_compare)
