"""Drivers of `falconryd sim`: lockstep in one process, or world + daemon as real processes.

The real-time driver does what an operator does in the lab: it starts the
world (standing in for Motive and the drone) and the daemon as separate
processes on loopback, waits for the daemon to come up, sends `start`
through the control socket, watches `status` while the flight goes on, and
finally stops the daemon with SIGTERM (which lands it if it still flies).

It then judges the flight as lockstep does (`sim/verdict.py`): the world's
truth log is merged into the daemon's flight log (so speed, keep-out and
fence are measured on the true drone, not on what the daemon believed),
every expectation of the scenario is checked, and a run whose world fell
behind the wall clock is reported invalid, never passed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from falconryd.errors import FalconrydError
from falconryd.flightlog.cli import format_metrics
from falconryd.flightlog.metrics import compute_metrics, config_of
from falconryd.flightlog.reader import ChannelData, FlightLog, LogError, load_log
from falconryd.preflight import problems
from falconryd.sim.scenarios import Scenario
from falconryd.sim.verdict import Verdict, WorldEnd, evaluate, observe_log, verdict

READY_TIMEOUT_S = 30.0
DAEMON_READY_TIMEOUT_S = 90.0  # a loaded host (the stress bench) slows the daemon's start a lot
LANDED_HOLD_S = 2.0
REFUSED_END_S = 10.0  # `start` refused this long, nothing left scheduled: it will not fly
# States no flight leaves without the operator: after a flight, the run is over in them.
AT_REST = frozenset({"idle", "halted", "estop"})


class FlightEnd:
    """When a real-time run is over before its scenario's duration (sans-IO: `update(t, …)`).

    Over when the drone rests on the palm for LANDED_HOLD_S; or, once nothing is left in the
    scenario's schedule (operator commands, faults), when a flight that began has sat for
    LANDED_HOLD_S in a state only the operator leaves (landed in place, halted, e-stopped),
    or when `start` has been refused for REFUSED_END_S. Waiting out the full duration then
    would only record a drone on the floor (a stress table flies hundreds of these).
    """

    def __init__(self, sc: Scenario) -> None:
        ends = [c[0] for c in sc.operator.commands]
        ends += [f.t + (0.0 if math.isinf(f.duration_s) else f.duration_s) for f in sc.faults]
        self.quiet_after = max([sc.operator.start_s, *ends])
        self.flew = False
        self._since: tuple[str, float] | None = None  # (what, since when)
        self.reason: str | None = None

    def update(self, t: float, state: str | None, refused: bool) -> bool:
        """True when the run is over; `state` the daemon's, `refused` the last `start`'s."""
        if state is not None and state not in AT_REST:
            self.flew = True
        if state == "landed_on_palm":
            what, hold = "on the palm", LANDED_HOLD_S
        elif t < self.quiet_after:
            what, hold = "", math.inf
        elif self.flew and state in AT_REST:
            what, hold = f"down and {state}", LANDED_HOLD_S
        elif refused and not self.flew:
            what, hold = "start refused", REFUSED_END_S
        else:
            what, hold = "", math.inf
        if not what:
            self._since = None
            return False
        if self._since is None or self._since[0] != what:
            self._since = (what, t)
        if t - self._since[1] >= hold:
            self.reason = what
            return True
        return False


def _out_dir(args: argparse.Namespace, sc: Scenario) -> Path:
    if args.out:
        out = Path(args.out)
    else:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        out = Path("runs") / f"{stamp}-{sc.name}-{args.planner}-{args.backend}-s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    return out


def _plots(log: Path, out: Path, args: argparse.Namespace) -> list[Path]:
    if args.no_plots:
        return []
    try:
        from falconryd.flightlog.plots import plot_log

        return plot_log(log, out)
    except ImportError as exc:  # matplotlib is the optional `plot` extra
        print(f"falconryd: plots skipped ({exc}; pip install 'falconryd[plot]')", file=sys.stderr)
        return []


def _finish(
    args: argparse.Namespace, metrics: dict[str, Any], log: Path, plots: list[Path], extra: dict
) -> int:
    if args.json:
        print(json.dumps({**metrics, **extra, "log": str(log), "plots": [str(p) for p in plots]}))
    else:
        print()
        print(format_metrics(metrics))
        print()
        for k, v in extra.items():
            if k != "verdict":
                print(f"{k}: {v}")
        if "verdict" in extra:
            print(f"verdict: {extra['verdict']}")
        print(f"flight log: {log}")
        for p in plots:
            print(f"plot: {p}")
    ok = extra.get("passed", True)
    return 0 if ok else 1


def _progress_line(t: float, st: dict[str, Any]) -> str:
    """One line of live progress from a status reply (missing values print as -)."""

    def num(v: Any, unit: str) -> str:
        return f"{v:5.2f}{unit}" if isinstance(v, (int, float)) else "   - " + unit

    dist = st.get("distances") or {}
    d = st.get("d", dist.get("d_hand_m"))
    r = st.get("r", dist.get("r_drone_chest_m"))
    to_palm = dist.get("drone_palm_m")
    return (
        f"t={t:6.2f}s  {st.get('state') or '?':<15} {st.get('gesture') or '-':<9} "
        f"d={num(d, 'm')}  r={num(r, 'm')}  to palm={num(to_palm, 'm')}"
    )


# ------------------------------------------------------------------ lockstep


def run_lockstep_cli(args: argparse.Namespace, sc: Scenario) -> int:
    from falconryd.sim.lockstep import Lockstep

    out = _out_dir(args, sc)
    log = out / "flight.mcap"
    live = not (args.quiet or args.json)

    def progress(t: float, st: dict[str, Any]) -> None:
        print(_progress_line(t, st), file=sys.stderr, flush=True)

    run = Lockstep(sc, seed=args.seed, planner=args.planner, backend=args.backend, log_path=log)
    view = _live_view(args, run)
    wall0 = time.monotonic()

    def paced(t: float, st: dict[str, Any]) -> None:
        # A live viewer watches in real time: simulated time never runs ahead of the wall.
        time.sleep(max(0.0, wall0 + t - time.monotonic()))
        if live:
            progress(t, st)

    try:
        result = run.run(paced if view is not None else progress if live else None)
    finally:
        if view is not None:
            view.close()
    wall = time.monotonic() - wall0
    _say(live and not args.no_plots, "rendering the plots …")
    plots = _plots(log, out, args)
    extra = {
        "scenario": sc.name,
        "planner": result.planner,
        "backend": result.backend,
        "seed": args.seed,
        "final_state": result.final_state,
        "sim_time_s": round(result.sim_time_s, 2),
        "speedup": round(result.sim_time_s / wall, 1) if wall > 0 else None,
        "checks": result.checks,
        "failed": [k for k, ok in result.checks.items() if not ok],
        "passed": result.passed,
        "verdict": Verdict(result.checks).summary,
    }
    return _finish(args, result.metrics, log, plots, extra)


def _is_ready(st: dict[str, Any]) -> bool:
    """The daemon's own word (`status` → `daemon.ready`): connected, startable, checks pass."""
    return bool((st.get("daemon") or {}).get("ready"))


def _not_ready_reason(st: dict[str, Any]) -> str:
    """Why a daemon's status is not `ready`, in the checklist's own words."""
    if not st:
        return "no status from the daemon"
    waiting = (st.get("daemon") or {}).get("waiting_for") or []
    failed = problems(st.get("preflight") or {})
    return "; ".join(failed) or "waiting for " + " and ".join(map(str, waiting))


def _say(enabled: bool, text: str) -> None:
    """What the run is doing or waiting for, on stderr (the silent stretches)."""
    if enabled:
        print(text, file=sys.stderr, flush=True)


def _live_view(args: argparse.Namespace, run: Any) -> Any:
    """`--live` in lockstep: a live view fed by the run's flight-log tap, or None."""
    if not getattr(args, "live", False):
        return None
    from falconryd.config import LiveSettings
    from falconryd.flightlog.live import LiveView

    view = LiveView(
        LiveSettings(enabled=True, port=args.live_port),
        epoch_offset_ns=run.recorder.epoch_offset_ns,
    )
    run.recorder.add_live(view)
    print(f"live view: {view.url} (Foxglove: Open connection → Foxglove WebSocket)",
          file=sys.stderr)  # fmt: skip
    return view


# ------------------------------------------------------------------ real time


def free_udp_port(pair: bool = False) -> int:
    """A free UDP port on loopback (with the next one free too, when `pair`)."""
    for _ in range(200):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if not pair:
            return port
        if port < 65535:
            try:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s2:
                    s2.bind(("127.0.0.1", port + 1))
                return port
            except OSError:
                continue
    raise FalconrydError("no free UDP port (pair) on 127.0.0.1")


def read_ready(
    proc: subprocess.Popen[str], timeout_s: float, what: str = "world", key: str = "ready"
) -> dict[str, Any]:
    """The one-line JSON ready report of the world (or the proxy); FalconrydError if it dies
    or stays silent."""
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise FalconrydError(f"the {what} process exited early (code {proc.returncode})")
        readable, _, _ = select.select([proc.stdout], [], [], 0.1)
        if not readable:
            continue
        line = proc.stdout.readline()
        with contextlib.suppress(json.JSONDecodeError):
            msg = json.loads(line)
            if isinstance(msg, dict) and msg.get(key):
                return msg
    raise FalconrydError(f"the {what} process did not report ready within {timeout_s:.0f} s")


def daemon_config(
    sc: Scenario, ready: dict[str, Any], backend: str, planner: str, workdir: Path
) -> dict[str, Any]:
    """The daemon configuration that points it at the world's endpoints."""
    host, natnet_port = ready["natnet"]
    if backend == "crazyradio":
        uri = f"udp://{ready['crtp'][0]}:{ready['crtp'][1]}"
    else:
        uri = f"mavlink+udp://{ready['mavlink'][0]}:{ready['mavlink'][1]}"
    return {
        "mocap": {
            "server_address": host,
            "local_interface": "127.0.0.1",
            "multicast": bool(ready.get("multicast", False)),
            "command_port": int(natnet_port),
            "data_port": int(natnet_port) + 1,
            "up_axis": "y",
        },
        "user": {"arm_length_m": float(sc.human.arm_length_m)},
        "planner": {"kind": planner},
        "radio": {"uri": uri, "connect_timeout_s": 20.0},
        "daemon": {
            "control_socket": str(workdir / "control.sock"),
            "flightlog_dir": str(workdir / "flights"),
            "shutdown_timeout_s": 15.0,
        },
    }


def daemon_status(sock: Path) -> dict[str, Any] | None:
    from falconryd.control import request

    try:
        return request(sock, "status", timeout_s=2.0)
    except FalconrydError:
        return None


def status_body(resp: dict[str, Any] | None) -> dict[str, Any]:
    if not resp:
        return {}
    inner = resp.get("result", resp)
    return inner if isinstance(inner, dict) else {}


def read_report(proc: subprocess.Popen[str]) -> dict[str, Any] | None:
    """The world's closing JSON line (`"done": true`) from its remaining stdout, once it ended."""
    if proc.stdout is None:
        return None
    report = None
    with contextlib.suppress(OSError, ValueError):
        for line in proc.stdout.read().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                msg = json.loads(line)
                if isinstance(msg, dict) and msg.get("done"):
                    report = msg
    return report


def with_truth(flight: FlightLog, truth_log: Path, t0: float) -> FlightLog:
    """The daemon's flight log with the world's /truth merged in, on the daemon's clock
    (the world's time zero is `t0` on the shared monotonic clock)."""
    truth = load_log(truth_log).channel("/truth")
    flight.channels["/truth"] = ChannelData("/truth", truth.t + t0, truth.messages)
    return flight


def judge_realtime(
    sc: Scenario,
    flight: FlightLog,
    report: dict[str, Any] | None,
    t_stop: float | None = None,
    t0: float | None = None,
    world_stopped_s: float = 0.0,
) -> tuple[dict[str, Any], Verdict]:
    """Metrics (on the truth, with the daemon's `final_state`) and verdict of a real-time
    flight, as lockstep judges one (`world_stopped_s`: a deliberate SIGSTOP of the world)."""
    cfg, _ = config_of(flight)
    metrics = compute_metrics(flight, t0=t0)
    states = flight.channel("/flight/state")
    before = states.t <= t_stop if t_stop is not None else np.ones(len(states.t), dtype=bool)
    names = [s for s, ok in zip(states.strings("state"), before, strict=True) if ok and s]
    final_state = (names[-1] if names else "unknown").lower()
    metrics["final_state"] = final_state
    observed = observe_log(
        cfg, states, flight.channel("/gesture"), flight.channel("/truth"), t_end=t_stop,
        events=flight.channel("/events"),
    )  # fmt: skip
    if report is None:
        end = WorldEnd(motors_on=True, locked=False, position=(np.nan, np.nan, np.nan))
        checks = evaluate(sc, metrics, final_state, observed, end, sigterm_s=None)
        return metrics, Verdict(checks, "the world process gave no closing report")
    end = WorldEnd.from_report(report)
    sigterm_s = min((f.t for f in sc.faults if f.kind == "sigterm"), default=None)
    checks = evaluate(sc, metrics, final_state, observed, end, sigterm_s=sigterm_s)
    return metrics, verdict(checks, end, stopped_s=world_stopped_s)


STALL_AFTER_APPROACH_S = 1.0  # a stall is injected this long into the approach


def args_f(args: argparse.Namespace, name: str) -> float:
    return float(getattr(args, name, 0.0) or 0.0)


def _impaired(args: argparse.Namespace) -> bool:
    return any(args_f(args, k) > 0 for k in ("radio_loss", "radio_delay", "radio_reorder"))


def stall_process(proc: subprocess.Popen[Any], seconds: float) -> None:
    """SIGSTOP `proc` for `seconds`, then SIGCONT (the caller waits: it is the driver)."""
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        proc.send_signal(signal.SIGCONT)


def start_proxy(dcfg: dict[str, Any], args: argparse.Namespace, out: Path) -> subprocess.Popen[str]:
    """A degraded radio (`sim/udp_proxy.py`) in front of the drone endpoint; the daemon's
    radio URI is pointed at it."""
    scheme, _, hostport = dcfg["radio"]["uri"].partition("://")
    cmd = [
        sys.executable, "-m", "falconryd.sim.udp_proxy", "--target", hostport,
        "--loss", str(args_f(args, "radio_loss")), "--delay", str(args_f(args, "radio_delay")),
        "--reorder", str(args_f(args, "radio_reorder")), "--seed", str(args.seed),
        "--hold",  # clean through the connect; degraded from the scenario's start (below)
    ]  # fmt: skip
    log = (out / "proxy.log").open("w")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True)
    log.close()
    msg = read_ready(proc, READY_TIMEOUT_S, what="radio proxy")
    host, port = msg["listen"]
    dcfg["radio"]["uri"] = f"{scheme}://{host}:{port}"
    return proc


def stop_process(proc: subprocess.Popen[Any], timeout_s: float) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
        return None


def last_error(log: Path) -> str:
    """The last ERROR line of a process log (or its last line), for a one-line failure message."""
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return f"see {log}"
    errors = [ln for ln in lines if "ERROR" in ln or "CRITICAL" in ln]
    pick = errors[-1] if errors else (lines[-1] if lines else "no output")
    return f"{pick.split(': ', 1)[-1]} (log: {log})"


def _world_priority() -> None:
    """Run the world ahead of the daemon where the OS lets us (root): in the lab, Motive and
    the drone are other machines that a busy lab PC cannot slow down; here they share its cores.
    """
    with contextlib.suppress(OSError):
        os.nice(-5)


def run_realtime_cli(args: argparse.Namespace, sc: Scenario) -> int:
    """Fly `sc` in real time; the daemon's config, socket and logs live in a scratch
    directory removed at the end (its flight log is copied into the run's `--out` first)."""
    # SIGTERM (a harness stopping the run, systemd) unwinds like Ctrl-C: the `finally`s stop
    # the daemon (it lands first) and the world — Python's default would leave both running.
    previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    work = Path(tempfile.mkdtemp(prefix="falconryd-sim-"))
    try:
        return _run_realtime(args, sc, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
        signal.signal(signal.SIGTERM, previous)


def _exit_on_sigterm(signum: int, _frame: Any) -> None:
    raise SystemExit(128 + signum)


def _run_realtime(args: argparse.Namespace, sc: Scenario, work: Path) -> int:
    from falconryd.control import request

    out = _out_dir(args, sc)
    live = not (args.quiet or args.json)
    resolved = sc.resolve(args.seed)
    natnet_port = free_udp_port(pair=True)
    world_cmd = [
        sys.executable, "-m", "falconryd", "world",
        "--seed", str(args.seed),
        "--natnet-port", str(natnet_port),
        "--crtp-port", str(free_udp_port()),
        "--mavlink-port", str(free_udp_port()),
        "--truth-log", str(out / "truth.mcap"),
        "--hold",  # the scenario starts once the daemon is up (a loaded host starts it slowly)
    ]  # fmt: skip
    world_cmd += (
        ["--scenario-file", args.scenario_file] if args.scenario_file else ["--scenario", sc.name]
    )
    key_file = getattr(args, "mavlink_signing_key", None)
    if key_file:
        world_cmd += ["--mavlink-signing-key", key_file]  # and the daemon signs with it below
    world_log = (out / "world.log").open("w")
    daemon_log = (out / "daemon.log").open("w")
    _say(live, "starting the world (fake Motive, drone endpoints) …")
    world = subprocess.Popen(
        world_cmd, stdout=subprocess.PIPE, stderr=world_log, text=True, preexec_fn=_world_priority
    )
    daemon: subprocess.Popen[Any] | None = None
    daemon_rc: int | None = None
    ready: dict[str, Any] | None = None
    proxy: subprocess.Popen[str] | None = None
    stalls: list[dict[str, Any]] = []
    not_ready: str | None = None  # why the daemon was not ready when the scenario began
    start_refused: str | None = None  # the last refusal of `start`, while it never flew
    approach_t: float | None = None
    operator_log: list[dict[str, Any]] = []  # the scenario's further operator commands, as sent
    radio_degraded_t: float | None = None  # when the proxy began to degrade, in flight
    try:
        ready = read_ready(world, READY_TIMEOUT_S)
        t0 = float(ready["t0_monotonic"])
        cfg_path = work / "falconryd.yaml"
        dcfg = daemon_config(resolved, ready, args.backend, args.planner, work)
        if getattr(args, "live", False):
            dcfg["live"] = {"enabled": True, "port": args.live_port}
            print(f"live view: ws://127.0.0.1:{args.live_port} (Foxglove: Open connection → "
                  "Foxglove WebSocket)", file=sys.stderr)  # fmt: skip
        if key_file:
            dcfg["radio"]["signing_key_file"] = str(Path(key_file).resolve())
        if _impaired(args):
            proxy = start_proxy(dcfg, args, out)
        cfg_path.write_text(yaml.safe_dump(dcfg))
        sock = work / "control.sock"
        daemon_cmd = [sys.executable, "-m", "falconryd", "run", "--config", str(cfg_path)]
        _say(live, "starting the daemon; waiting for its control socket …")
        daemon = subprocess.Popen(daemon_cmd, stdout=daemon_log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + DAEMON_READY_TIMEOUT_S
        while daemon_status(sock) is None:
            if daemon.poll() is not None:
                daemon_log.flush()
                raise FalconrydError(
                    f"the daemon exited early (code {daemon.returncode}): "
                    f"{last_error(out / 'daemon.log')}"
                )
            if time.monotonic() > deadline:
                raise FalconrydError("the daemon did not answer on its control socket in time")
            time.sleep(0.1)
        # The daemon is up: let it become ready (mocap, radio) on the world at rest, then
        # start the scenario's time, so its script meets a daemon that is there.
        ready_by = time.monotonic() + DAEMON_READY_TIMEOUT_S
        st0 = status_body(daemon_status(sock))
        while not _is_ready(st0) and time.monotonic() < ready_by:
            if daemon.poll() is not None:
                break
            time.sleep(0.2)
            st0 = status_body(daemon_status(sock))
        # Never ready: say why (the pre-flight checks that failed last), then fly the scenario
        # anyway — its `start` is refused for as long as they fail, and the verdict says so.
        not_ready = None if _is_ready(st0) else _not_ready_reason(st0)
        if not_ready:
            print(f"warning: the daemon was not ready after {DAEMON_READY_TIMEOUT_S:.0f} s: "
                  f"{not_ready}", file=sys.stderr)  # fmt: skip
        world.send_signal(signal.SIGUSR1)
        in_flight = getattr(args, "radio_degrade_at", "start") == "approach"
        if proxy is not None and not in_flight:
            proxy.send_signal(signal.SIGUSR1)  # the radio degrades from now on
        t0 = float(read_ready(world, READY_TIMEOUT_S, key="started")["t0_monotonic"])
        if live:
            print(f"world and daemon up ({args.backend} backend, {args.planner} planner)",
                  file=sys.stderr)  # fmt: skip
        started = False
        end = FlightEnd(resolved)
        commands = sorted(resolved.operator.commands)  # the operator's further commands, due
        sigterm_t = min((f.t for f in resolved.faults if f.kind == "sigterm"), default=None)
        sent_sigterm = False
        last_print = -1.0
        while True:
            t = time.monotonic() - t0
            if t > resolved.duration_s or daemon.poll() is not None:
                break
            if not started and t >= resolved.operator.start_s:
                # Refused while the daemon is not ready yet (no mocap, no link): ask again.
                reply = request(sock, "start", timeout_s=5.0)
                started = bool(reply.get("ok"))
                start_refused = None if started else str(reply.get("error") or "refused")
            while commands and t >= commands[0][0]:
                _t_cmd, name = commands.pop(0)
                try:
                    reply = request(sock, name, timeout_s=5.0)
                except FalconrydError as exc:  # the daemon did not answer: said, not fatal
                    reply = {"ok": False, "error": str(exc)}
                operator_log.append({"t": round(t, 2), "command": name, "ok": bool(reply.get("ok")),
                                     "error": reply.get("error")})  # fmt: skip
                said = "ok" if reply.get("ok") else str(reply.get("error") or "refused")
                _say(live, f"operator: {name}: {said}")
            if sigterm_t is not None and not sent_sigterm and t >= sigterm_t:
                daemon.send_signal(signal.SIGTERM)
                sent_sigterm = True
            st = status_body(daemon_status(sock))
            if st.get("state") == "approach" and approach_t is None:
                approach_t = t
            if approach_t is not None and t >= approach_t + STALL_AFTER_APPROACH_S:
                # Host faults, once each: the process frozen as a busy or swapping PC would.
                for who, proc, secs in (("daemon", daemon, args_f(args, "stall_daemon")),
                                        ("world", world, args_f(args, "stall_world"))):  # fmt: skip
                    if secs > 0 and not any(x["who"] == who for x in stalls):
                        stalls.append({"who": who, "t": round(t, 2), "s": secs})
                        stall_process(proc, secs)
                if proxy is not None and in_flight and radio_degraded_t is None:
                    radio_degraded_t = round(t, 2)  # the link goes bad in flight, from now on
                    proxy.send_signal(signal.SIGUSR1)
            if live and t - last_print >= 0.5 and st:
                print(_progress_line(t, st), file=sys.stderr, flush=True)
                last_print = t
            if end.update(t, st.get("state"), refused=start_refused is not None):
                _say(live, f"flight over at {t:.1f} s: {end.reason}")
                break
            time.sleep(0.1)
        t_stop = time.monotonic()
        _say(live, "flight over: stopping the daemon (SIGTERM: it lands if flying, then exits) …")
        daemon_rc = stop_process(daemon, 30.0)
        if sent_sigterm:  # judged after the daemon's own shutdown landing
            t_stop = time.monotonic()
    finally:
        if daemon is not None and daemon.poll() is None:
            with contextlib.suppress(OSError):  # never leave it stopped
                daemon.send_signal(signal.SIGCONT)
            daemon_rc = stop_process(daemon, 30.0)
        _say(live, "stopping the world …")
        stop_process(world, 10.0)
        report = read_report(world)
        proxy_counters = None
        if proxy is not None:
            stop_process(proxy, 5.0)
            proxy_counters = read_report(proxy)
        # What the world said at its start and its end (t0, lag, touchdowns), for analysis.
        (out / "world.json").write_text(json.dumps({"ready": ready, "report": report}))
        world_log.close()
        daemon_log.close()
    # One log per flight (flightlog/flights.py): the run's flight, else (no flight began)
    # the newest idle log, which holds what the daemon saw.
    logs = sorted((work / "flights").glob("flight-*.mcap")) or sorted(
        (work / "flights").glob("idle-*.mcap")
    )
    if not logs:
        raise FalconrydError(f"the daemon wrote no flight log; see {out / 'daemon.log'}")
    log = out / "flight.mcap"
    log.write_bytes(logs[-1].read_bytes())
    _say(live, "reading the flight log: metrics" + ("" if args.no_plots else " and plots") + " …")
    try:
        flight = with_truth(load_log(log), out / "truth.mcap", t0)
    except LogError as exc:
        raise FalconrydError(f"cannot judge the flight: {exc}") from None
    # Times from the world's zero, as the live progress and the scenario count them; the
    # daemon's log cannot know the scenario or the seed: this run does.
    stopped = sum(x["s"] for x in stalls if x["who"] == "world")
    metrics, v = judge_realtime(resolved, flight, report, t_stop, t0=t0, world_stopped_s=stopped)
    metrics.update(scenario=sc.name, seed=args.seed)
    plots = _plots(log, out, args)
    extra = {
        "scenario": sc.name,
        "planner": args.planner,
        "backend": args.backend,
        "seed": args.seed,
        "daemon_exit": daemon_rc,
        "world_lag_max_s": (report or {}).get("world_lag_max_s"),
        "world_events": (report or {}).get("flapper_events"),
        "motor_cuts_in_air": (report or {}).get("motor_cuts_in_air"),
        "touchdowns": (report or {}).get("touchdowns"),
        "stalls": stalls,
        "not_ready_at_start": not_ready,
        "start_refused": start_refused,
        "operator_commands": operator_log,
        "radio_proxy": proxy_counters,
        "radio_degraded_t": radio_degraded_t,
        "checks": v.checks,
        "failed": v.failed,
        "valid": v.invalid is None,
        "passed": v.passed,
        "verdict": v.summary,
    }
    return _finish(args, metrics, log, plots, extra)
