"""`falconryd run`: the real-time service — a clock and transports around the sans-IO Station.

All decisions are the `Station`'s (`station.py`), the same object lockstep
drives; this module only moves bytes and time. One `asyncio.TaskGroup`:

    control   unix-socket JSON-lines server (falconryd start|stop|land|estop|reset|status)
    mocap     NatNet sockets (`MocapTransport`, newest frame wins) → Station.datagram_received
    radio     the backend's `async with` lifetime: the transport adapter of the Station's
              protocol (datagrams both ways, `transmit(data, lane)`)
    station   the one timer: sleeps until Station.next_deadline(), runs handle_deadline
              (planner tick, setpoints, radio keep-alives and retries, NatNet retries)
    ready     READY=1 once the mocap handshake is done and the backend is connected
    watchdog  WATCHDOG=1 while the station timer ticks on time
    status    STATUS= updates
    supervisor  waits for a stop request, runs Station.shutdown, then ends the group

Shutdown (hypercorn's pattern): SIGTERM/SIGINT sets a stop request; the
supervisor runs the Station's one landing path, keeps the timer running
until the drone is down or `daemon.shutdown_timeout_s` passes, then raises
`_Shutdown` so the TaskGroup cancels everything; exit 0. A second signal
forces the exit at once, after one last safe command (`Station.final_land`:
an on-board land in place, which the drone completes without us). A task
that fails is logged with its traceback and starts the same landing
sequence; the exit code is then 1 so systemd restarts the service — which
comes up disarmed (IDLE) and never resumes a flight.
"""

from __future__ import annotations

import asyncio
import contextlib
import faulthandler
import logging
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any, NoReturn

from falconryd import __version__
from falconryd.aio import wait_event
from falconryd.config import Config
from falconryd.control import CommandError, ControlServer
from falconryd.errors import FalconrydError
from falconryd.events import ActionSent, VehicleRefused
from falconryd.flightlog.flights import FlightLogs, Kind
from falconryd.flightlog.messages import run_msg
from falconryd.flightlog.recorder import flight_log_problem
from falconryd.flightlog.session import SessionError, SessionStore, check_label, utc_stamp
from falconryd.fsm.flight import FlightState
from falconryd.latency_trace import LatencyTrace
from falconryd.latency_trace import from_env as latency_trace_from_env
from falconryd.loop_watchdog import BEAT_PERIOD_S, LoopWatchdog, StallMonitor, classify_stall
from falconryd.mocap.receiver import MocapTransport
from falconryd.preflight import Checklist, run_checks
from falconryd.radio.base import Backend, Lane, backend_name, backend_row, parse_uri
from falconryd.station import Dest, Output, Source, Station
from falconryd.systemd import Notifier, watchdog_loop
from falconryd.ticker import Schedule
from falconryd.user import user_status

log = logging.getLogger("falconryd.daemon")

TEST_HOOKS_ENV = "FALCONRYD_TEST_HOOKS"  # "1" enables the hidden `_stall` control command
STATUS_PERIOD_S = 1.0
LAST_COMMAND_TIMEOUT_S = 1.0
DRAIN_TIMEOUT_S = 3.0  # after the landing: wait this long for the protocol's last answers
# A stop that has not ended this long after its own bounds dumps every thread's stack to
# stderr (the journal): a hung shutdown names where it hangs before systemd kills it.
HUNG_STOP_MARGIN_S = 5.0
TIMER_SPIN_S = 0.0015  # the last stretch before a deadline: a blocking high-resolution sleep
HEALTH_PERIODS = 3.0  # the watchdog: the tick may be this many periods late before it is sick


class _Shutdown(Exception):
    """Raised inside the TaskGroup to end it (not an error)."""


class Daemon:
    """The service. `await Daemon(cfg).run()` returns the process exit code."""

    def __init__(
        self,
        cfg: Config,
        *,
        notifier: Notifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        test_hooks: bool | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.notifier = notifier or Notifier()
        self.test_hooks = (
            os.environ.get(TEST_HOOKS_ENV) == "1" if test_hooks is None else test_hooks
        )
        self.started_s = clock()
        # The Station first: a bad setting is refused before anything is created.
        row = backend_row(cfg.radio.uri)
        uri = parse_uri(cfg.radio.uri)
        self.backend_class = row.transport_class()
        self.station = Station(cfg, row, self.backend_class.make_protocol(uri, cfg.radio))
        self.core = self.station.core
        self.started_utc = utc_stamp()
        # A study session open when the daemon stopped goes on (its trial count, its user).
        self.sessions = SessionStore(cfg.daemon.flightlog_dir)
        resumed = self._resume_session()
        # One log per flight, an idle log between flights (flightlog/flights.py).
        self.flightlogs = self._open_flight_logs()
        self.recorder = self.flightlogs  # closed at exit
        self.log = self.flightlogs  # the Station's records go here (`write(records)`)
        self.log.write(resumed)
        self.mocap = MocapTransport(cfg.mocap, self._mocap_in, clock=clock)
        self.backend: Backend | None = None
        self.connected = False
        self.control = ControlServer(
            cfg.daemon.control_socket, self._commands(), mode=cfg.daemon.socket_mode
        )
        self.ready = False
        self.exit_code = 0
        self.stop_reason: str | None = None
        self._start_refused: str | None = None  # the last refusal of `start` that was logged
        self.failed: list[str] = []
        self._stop = asyncio.Event()
        self._force = asyncio.Event()
        self._wake = asyncio.Event()
        self._stall_s = 0.0
        self._crash_task: str | None = None
        self._signals = 0
        # The daemon watches itself: a loop heartbeat, and a thread that sees it stop.
        self.stall = StallMonitor()
        self.loop_watchdog: LoopWatchdog | None = None
        self._timer_busy_since: float | None = None
        self._last_tick_s: float | None = None
        self._ticks_seen = 0
        # FALCONRYD_LATENCY_TRACE (benchmarks): the arrival stamp of the newest frame ingested,
        # and of the last one a setpoint used (each frame is traced with the first setpoint).
        self.trace: LatencyTrace | None = latency_trace_from_env()
        self._newest_arrival_ns = 0
        self._traced_arrival_ns = 0

    # ------------------------------------------------------------------ set-up

    def _open_flight_logs(self) -> FlightLogs:
        from falconryd.flightlog.live import open_live_view

        offset = time.time_ns() - time.monotonic_ns()  # the loop clock's, as Recorder's own
        view = open_live_view(self.cfg.live, offset)  # one live view across every file
        return FlightLogs(
            self.cfg, run_msg=self._run_record, next_trial=self.sessions.next_trial,
            config=lambda: self.station.cfg, clock=self.clock,
            live=[view] if view is not None else [], epoch_offset_ns=offset,
        )  # fmt: skip

    def _run_record(self, kind: Kind, stamp: str, tags: Any) -> dict[str, Any]:
        """The `/run` record that begins each log: config (with the user), versions, session."""
        cfg, core = self.station.cfg, self.core
        return run_msg(
            cfg, backend=backend_name(cfg.radio.uri), uri=cfg.radio.uri, mode="daemon",
            version=__version__, started_utc=self.started_utc, log_kind=kind.value,
            log_started_utc=stamp, user=user_status(cfg, core.user_height_m, core.user_source),
            session=None if tags is None else dict(tags),
        )  # fmt: skip

    def _resume_session(self) -> list[Any]:
        """After a restart mid-study: the open session's user again (records to log)."""
        s = self.sessions.current
        if s is None or (s.arm_length_m is None and s.height_m is None):
            return []
        out = self.station.set_user(self.clock(), s.arm_length_m, s.height_m)
        if not (out.reply or {}).get("ok"):
            log.error("session %s: its user not restored: %s", s.id, (out.reply or {}).get("error"))
        self.cfg = self.station.cfg
        return out.records

    def _commands(self) -> dict[str, Callable[[dict[str, Any]], Any]]:
        cmds: dict[str, Callable[[dict[str, Any]], Any]] = {
            "status": lambda req: self.status(),
            "start": lambda req: self._flight_command("start"),
            "stop": lambda req: self._flight_command("stop"),
            "land": lambda req: self._flight_command("land"),
            "reset": lambda req: self._flight_command("reset"),
            "estop": lambda req: self._flight_command("estop"),
            "user_set": self._user_set,
            "session_start": self._session_start,
            "session_end": self._session_end,
            "session": lambda req: {"session": self.sessions.status()},
            "preflight": lambda req: self.preflight().as_dict(),
        }
        if self.test_hooks:
            cmds["_stall"] = self._stall
            cmds["_crash"] = self._crash
        return cmds

    # ------------------------------------------------------------------ the Station's I/O

    def _apply(self, out: Output) -> None:
        """Send the Station's datagrams, record its records, wake the timer."""
        tr = self.trace
        for d in out.datagrams:
            if d.dest is Dest.MOCAP:
                self.mocap.send([d.data])
                continue
            b = self.backend
            if b is None:
                continue
            traced = tr is not None and self._offer_trace(tr, d.lane)
            b.transmit(d.data, d.lane)
            if traced and tr is not None:
                tr.withdraw(d.lane.value)
        for r in out.records:
            if isinstance(r, ActionSent):
                log.info("radio: %s", r.action.kind.value)
            elif isinstance(r, VehicleRefused):
                log.warning("radio: the vehicle refused %s: %s", r.request, r.reason)
        self.log.write(out.records)
        self._wake.set()

    def _offer_trace(self, tr: LatencyTrace, lane: Lane) -> bool:
        if lane is Lane.POSE:
            tr.offer("pose", self._newest_arrival_ns, time.monotonic_ns())
            return True
        if lane is Lane.SETPOINT and self._newest_arrival_ns != self._traced_arrival_ns:
            self._traced_arrival_ns = self._newest_arrival_ns
            tr.offer("setpoint", self._newest_arrival_ns, time.monotonic_ns())
            return True
        return False

    def _mocap_in(self, data: bytes, now: float) -> None:
        if self.trace is not None:
            self._newest_arrival_ns = int(now * 1e9)
        self._apply(self.station.datagram_received(Source.MOCAP, data, now))

    def _radio_in(self, data: bytes, now: float) -> int | None:
        self._apply(self.station.datagram_received(Source.RADIO, data, now))
        return self.station.radio_accepted

    async def _timer(self) -> None:
        """The Station's one timer: run `handle_deadline` when `next_deadline` comes."""
        while True:
            due = self.station.next_deadline()
            now = self.clock()
            if now < due:
                self._wake.clear()
                wait = due - now - TIMER_SPIN_S
                if wait > 0:
                    await wait_event(self._wake, wait)
                    continue  # woken (the deadline may have moved) or nearly due
                time.sleep(max(0.0, due - now))  # sub-ms precision; blocks ≤ TIMER_SPIN_S
            if self._stall_s > 0:
                stall, self._stall_s = self._stall_s, 0.0
                log.warning("test hook: stalling the tick for %.1f s", stall)
                self._timer_busy_since = self.clock()
                await asyncio.sleep(stall)
            self._maybe_crash("tick")
            self._timer_busy_since = now = self.clock()
            try:
                self._apply(self.station.handle_deadline(now))
            finally:
                self._timer_busy_since = None
            tick = self.station.tick
            if tick is not None and tick.ticks != self._ticks_seen:
                self._ticks_seen = tick.ticks
                self._last_tick_s = self.clock()
            await asyncio.sleep(0)  # let datagrams in between deadlines

    # ------------------------------------------------------------------ commands

    def _flight_command(self, name: str) -> dict[str, Any]:
        if name == "start" and self.stop_reason is None and not self.ready:
            self._refuse_start(
                "refusing 'start': not ready (waiting for "
                + " and ".join(self._waiting_for())
                + ")"
            )
        startable = (FlightState.IDLE, FlightState.LANDED_ON_PALM)
        if name == "start" and self.stop_reason is None and self.station.state in startable:
            checklist = self.preflight()  # the flight log's own check is one of them
            if not checklist.passed:
                self._refuse_start(checklist.refusal())
        if name == "start":
            self._start_refused = None
        out = self.station.command(name, self.clock())
        self._apply(out)
        reply = out.reply or {}
        if name == "estop":
            log.warning(
                "operator: EMERGENCY STOP (sent=%s, state %s)", reply.get("sent"), reply["state"]
            )
            return reply
        if not reply.get("ok"):
            raise CommandError(str(reply.get("error")))
        log.info("operator: %s (%s → %s)", name, reply["prev"], reply["state"])
        return reply

    def _refuse_start(self, why: str) -> NoReturn:
        # In the log once per reason: a client asking again (falconryd sim, a script) does not
        # flood the journal, and whoever reads it later still sees why nothing flew.
        if why != self._start_refused:
            self._start_refused = why
            log.warning("operator: start refused: %s", why)
        raise CommandError(why)

    def _user_set(self, req: dict[str, Any]) -> dict[str, Any]:
        """`falconryd user set`: a new participant's arm length and height, refused in flight."""
        args = {k: req.get(k) for k in ("arm_length_m", "height_m") if req.get(k) is not None}
        if not args:
            raise CommandError("user_set: give arm_length_m and/or height_m")
        out = self.station.set_user(self.clock(), **args)
        self._apply(out)
        reply = out.reply or {}
        if not reply.get("ok"):
            raise CommandError(str(reply.get("error")))
        self.cfg = self.station.cfg
        return reply

    def _session_start(self, req: dict[str, Any]) -> dict[str, Any]:
        """`falconryd session start`: participant, condition, and the user set for them."""
        if self.station.flying:
            raise CommandError(f"refusing 'session start' in state {self.station.state.value}: "
                               "not while flying")  # fmt: skip
        try:
            participant = check_label("participant", req.get("participant"))
            condition = check_label("condition", req.get("condition"))
            self.sessions.refuse_if_open()
        except SessionError as exc:
            raise CommandError(str(exc)) from None
        user = None
        if req.get("arm_length_m") is not None or req.get("height_m") is not None:
            user = self._user_set(req)["user"]
        try:
            s = self.sessions.start(participant, condition, req.get("arm_length_m"),
                                    req.get("height_m"))  # fmt: skip
        except SessionError as exc:
            raise CommandError(str(exc)) from None
        log.info("session %s started: participant %s, condition %s", s.id, participant, condition)
        return {"session": self.sessions.status(), "user": user}

    def _session_end(self, req: dict[str, Any]) -> dict[str, Any]:
        """`falconryd session end` (not while flying: the trial in progress is the session's)."""
        if self.station.flying:
            raise CommandError(f"refusing 'session end' in state {self.station.state.value}: "
                               "not while flying")  # fmt: skip
        try:
            s = self.sessions.end()
        except SessionError as exc:
            raise CommandError(str(exc)) from None
        log.info("session %s ended after %d trial(s)", s.id, s.trials)
        return {"session": self.sessions.status()}

    async def _stall(self, req: dict[str, Any]) -> dict[str, Any]:
        """Test hook: the next tick hangs for `seconds` (the watchdog must notice)."""
        self._stall_s = float(req.get("seconds", 5.0))
        self._wake.set()
        return {"stalling_s": self._stall_s}

    def _crash(self, req: dict[str, Any]) -> dict[str, Any]:
        """Test hook: the named task ("status" or "tick") raises at its next run."""
        task = str(req.get("task", "status"))
        if task not in ("status", "tick"):
            raise CommandError(f"_crash: task must be 'status' or 'tick', got {task!r}")
        self._crash_task = task
        return {"crashing": task}

    def _maybe_crash(self, task: str) -> None:
        if self._crash_task == task:
            self._crash_task = None
            raise RuntimeError(f"test hook: task {task!r} crashed on purpose")

    def preflight(self) -> Checklist:
        """The pre-flight checklist now (what `start` requires)."""
        now = self.clock()
        tel = self.station.protocol.telemetry() if self.connected else None
        return run_checks(
            self.cfg,
            self.core.scene(now),
            tel,
            now,
            from_palm=self.station.state is FlightState.LANDED_ON_PALM,
            flightlog_error=flight_log_problem(
                self.flightlogs.recorder, self.flightlogs.open_error
            ),
            held_faults=self.core.pilot.safety.held_faults(now),
            battery_level=self.core.pilot.safety.battery.level,
        )

    async def _beat(self) -> None:
        """The loop's heartbeat: a gap between beats is a stall of the whole event loop."""
        while True:
            now = self.clock()
            gap = self.stall.beat(now)
            if gap is not None:
                self._apply(self.station.timing_fault(classify_stall(gap), now))
            await asyncio.sleep(BEAT_PERIOD_S)

    def _waiting_for(self) -> list[str]:
        out = []
        if not self.station.mocap_ready:
            out.append("mocap")
        if not self.connected:
            out.append("radio")
        return out or ["nothing"]

    def status(self) -> dict[str, Any]:
        now = self.clock()
        st = self.station.status(now)
        st["mocap"] = {**st["mocap"], **self.mocap.counters}
        tick, stream = self.station.tick, self.station.stream
        checklist = self.preflight()
        st["preflight"] = checklist.as_dict()
        # `ready` means ready to start: connected, at rest where `start` is legal, and every
        # pre-flight check passes.
        state = self.station.state
        startable = state in (FlightState.IDLE, FlightState.LANDED_ON_PALM)
        ready = self.ready and startable and checklist.passed
        waiting = [] if self.ready else self._waiting_for()
        if self.ready and not startable:
            why = self.core.pilot.status().get("needs_reset")
            what = f"{state.value}{': ' + why if why else ''}"
            latched = state in (FlightState.ESTOP, FlightState.HALTED)
            waiting = [f"reset ({what})" if latched else f"the flight to end ({what})"]
        elif self.ready and not checklist.passed:
            waiting = ["pre-flight checks (" + ", ".join(c.key for c in checklist.failed) + ")"]
        st["daemon"] = {
            "version": __version__,
            "pid": os.getpid(),
            "uptime_s": round(now - self.started_s, 3),
            "ready": ready,
            "connected": self.ready,
            "waiting_for": waiting,
            "loop": {
                "stalls": self.stall.stalls,
                "max_stall_s": round(self.stall.max_stall_s, 4),
                "stalls_seen_by_thread": self.loop_watchdog.seen if self.loop_watchdog else 0,
                "setpoint_gaps": self.station.setpoint_gaps.gaps,
                "max_setpoint_gap_s": round(self.station.setpoint_gaps.max_gap_s, 4),
            },
            "stopping": self.stop_reason,
            "failed_tasks": list(self.failed),
            "tick": _schedule_stats("tick", tick),
            "setpoint_stream": _schedule_stats("setpoint", stream),
            "tick_healthy": self._tick_healthy(now),
            "radio_uri": self.cfg.radio.uri,
            **self.flightlogs.status(),  # the file being written: a flight's or idle
            "session": self.sessions.status(),
            "control": self.control.stats(),
        }
        return st

    def _status_line(self) -> str:
        mocap = self.station.natnet.state
        radio = "connected" if self.connected else "connecting"
        text = f"{self.station.state.value}; mocap {mocap}; radio {radio}"
        if self.stop_reason:
            text = f"stopping ({self.stop_reason}): " + text
        return text

    # ------------------------------------------------------------------ tasks

    async def _radio(self) -> None:
        cfg = self.cfg.radio
        log.info("radio: connecting to %s", cfg.uri)
        backend = self.backend_class(
            parse_uri(cfg.uri), cfg, protocol=self.station.protocol, on_datagram=self._radio_in
        )
        backend.trace = self.trace
        # The Station polls the protocol (heartbeats, parameter retries) while it connects.
        self.backend = backend
        try:
            async with backend:
                self.connected = True
                log.info("radio: connected to %s", cfg.uri)
                try:
                    await asyncio.Event().wait()  # until cancelled: the Station does the work
                finally:
                    await self._last_safe_command()
                    self.connected = False
        finally:
            self.backend = None

    async def _mocap(self) -> None:
        await self.mocap.run(lambda now: self._apply(self.station.restart_mocap(now)))

    async def _ready(self) -> None:
        while not (self.station.mocap_ready and self.connected):
            await asyncio.sleep(0.02)
        self.ready = True
        log.info("ready: mocap streaming, radio connected")
        self.notifier.ready(self._status_line())
        await asyncio.Event().wait()

    async def _status_loop(self) -> None:
        last = ""
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            self._maybe_crash("status")
            line = self._status_line()
            if line != last:
                self.notifier.status(line)
                last = line

    async def _supervisor(self) -> None:
        await self._stop.wait()
        reason = self.stop_reason or "stop"
        self.notifier.stopping(f"stopping: {reason}")
        log.info("stopping: %s", reason)
        faulthandler.dump_traceback_later(
            self.cfg.daemon.shutdown_timeout_s + DRAIN_TIMEOUT_S + HUNG_STOP_MARGIN_S,
            file=sys.stderr,
        )
        now = self.clock()
        if self.backend is not None:
            self._apply(self.station.shutdown(reason, now))
            deadline = now + self.cfg.daemon.shutdown_timeout_s
            # The timer keeps running (its own task) until the drone is down or time is up.
            while self.station.flying and self.backend is not None and self.clock() < deadline:
                if await wait_event(self._force, 0.05):
                    break
            if self.station.flying:
                log.warning("stopping with the drone still %s", self.station.state.value)
            # The last actions (STOP_MOTORS / DISARM) until the protocol has its answers.
            end = self.clock() + DRAIN_TIMEOUT_S
            while self.station.protocol.busy() and not self._force.is_set():
                if self.clock() > end:
                    break
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.1)  # the sender thread's queue
        # The heartbeat task ends with the TaskGroup: its silence is not a stalled loop.
        if self.loop_watchdog is not None:
            self.loop_watchdog.stop()
        raise _Shutdown

    async def _last_safe_command(self) -> None:
        """Leaving the radio: if anything may still fly, one on-board land in place."""
        if self.backend is None or not self.station.flying:
            return
        out = self.station.final_land(self.clock())
        if not out.datagrams:
            log.error("last safe command failed: the protocol refused the land")
            return
        self._apply(out)
        end = self.clock() + LAST_COMMAND_TIMEOUT_S
        while self.station.protocol.busy() and self.clock() < end:
            self._apply(self.station.handle_deadline(self.clock()))  # its retries
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.05)  # the sender thread's queue
        log.warning("last safe command: on-board land in place sent")

    async def _guard(self, name: str, coro: Awaitable[Any]) -> None:
        """Run a task; a failure is logged with its traceback and stops the daemon safely."""
        try:
            await coro
        except (asyncio.CancelledError, _Shutdown):
            raise
        except Exception as exc:
            if isinstance(exc, FalconrydError):  # a named, expected failure: one clear line
                log.error("task %r failed: %s", name, exc)
            else:
                log.exception("task %r failed", name)
            self.failed.append(name)
            self.exit_code = 1
            # the reason names the error; its text is in the line just logged, not repeated
            self.request_stop(f"task {name} failed ({type(exc).__name__})")
            if name in ("station", "radio"):
                # No timer or no radio: nothing can land us from here but the backend itself.
                raise
            await asyncio.Event().wait()  # let the supervisor land us, then cancel

    @property
    def forced(self) -> bool:
        return self._force.is_set()

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop.set()

    def _tick_healthy(self, now: float) -> bool:
        period = self.station.tick_period_s
        busy = self._timer_busy_since
        if busy is not None and now - busy > HEALTH_PERIODS * period:
            return False
        last = self._last_tick_s
        return last is not None and now - last <= (HEALTH_PERIODS + 1.0) * period

    def _healthy(self, now: float) -> bool:
        """For the watchdog: the tick runs on time; before it first runs (connecting), the
        event loop running this check is the proof of life."""
        if self._last_tick_s is None and self._timer_busy_since is None:
            return self.stop_reason is None
        return self._tick_healthy(now)

    def _on_signal(self, signame: str) -> None:
        self._signals += 1
        if self._signals == 1:
            log.info("%s: landing if flying, then exiting", signame)
            self.request_stop(signame)
        else:
            log.warning("%s again: forcing exit after one last safe command", signame)
            self._force.set()

    # ------------------------------------------------------------------ run

    async def run(self) -> int:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig.name)
        self.notifier.status("starting: waiting for mocap and radio")
        log.info(
            "falconryd %s: mocap %s:%d, radio %s, control %s",
            __version__,
            self.cfg.mocap.server_address,
            self.cfg.mocap.command_port,
            self.cfg.radio.uri,
            self.cfg.daemon.control_socket,
        )
        self._apply(self.station.start(self.clock()))
        self.loop_watchdog = LoopWatchdog(self.stall, clock=self.clock)
        self.loop_watchdog.start()
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._guard("control", self.control.serve()))
                tg.create_task(self._guard("mocap", self._mocap()))
                tg.create_task(self._guard("radio", self._radio()))
                tg.create_task(self._guard("station", self._timer()))
                tg.create_task(self._guard("ready", self._ready()))
                tg.create_task(self._guard("watchdog", watchdog_loop(self.notifier, self._healthy)))
                tg.create_task(self._guard("status", self._status_loop()))
                tg.create_task(self._guard("beat", self._beat()))
                tg.create_task(self._supervisor())
                if self.trace is not None:
                    tg.create_task(self._guard("trace", self.trace.run()))
        except* _Shutdown:
            pass
        except* Exception:
            self.exit_code = 1  # already logged by _guard
        finally:
            self.loop_watchdog.stop()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            with contextlib.suppress(Exception):
                self.flightlogs.close()
            if self.trace is not None:
                self.trace.close()
            self.notifier.close()
            faulthandler.cancel_dump_traceback_later()
        log.info("exit %d", self.exit_code)
        return self.exit_code


def _schedule_stats(name: str, sched: Schedule | None) -> dict[str, Any]:
    return {"name": name, **(sched.stats() if sched is not None else {})}


def run_daemon(cfg: Config) -> int:
    """Run the service until it is stopped; the process exit code."""
    daemon = Daemon(cfg)
    code = asyncio.run(daemon.run())
    if daemon.forced:
        # Forced: do not wait for library threads (cflib's link, executors) to wind down.
        logging.shutdown()
        os._exit(code)
    return code
