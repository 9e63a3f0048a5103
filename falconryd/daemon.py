"""`falconryd run`: the real-time service, asyncio wiring around the sans-IO `Core`.

One `asyncio.TaskGroup` holds every task:

    control   unix-socket JSON-lines server (falconryd start|stop|land|estop|reset|status)
    mocap     NatNet receiver → Core.on_frame → backend.send_pose (newest frame wins)
    radio     the backend's `async with` lifetime, and inside it:
      tick      10 Hz on absolute deadlines: Core.on_tick → action queue
      actions   performs RadioActions in order (EMERGENCY_STOP goes out at once)
      setpoints planner.setpoint_rate_hz: Core.setpoint → backend.send_setpoint
    ready     READY=1 once the mocap handshake is done and the backend is connected
    watchdog  WATCHDOG=1 while the tick loop is healthy
    status    STATUS= updates; re-resolves body names after a new MODELDEF
    supervisor  waits for a stop request, lands, then ends the group

Shutdown (hypercorn's pattern): SIGTERM/SIGINT sets a stop request; the
supervisor lands if anything flies, keeps ticking until the drone is down
or `daemon.shutdown_timeout_s` passes, then raises `_Shutdown` so the
TaskGroup cancels everything; exit 0. A second signal forces the exit at
once, after one last safe command (an on-board land in place, which the
drone completes without us). A task that fails is logged with its
traceback and starts the same landing sequence; the exit code is then 1 so
systemd restarts the service — which comes up disarmed (IDLE) and never
resumes a flight.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import signal
import time
from collections.abc import Awaitable, Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from falconryd import __version__
from falconryd.config import Config
from falconryd.control import CommandError, ControlServer
from falconryd.core import Core
from falconryd.errors import BackendError, FalconrydError
from falconryd.flightlog.messages import run_msg
from falconryd.flightlog.recorder import flight_log_problem
from falconryd.fsm.flight import FlightState
from falconryd.latency_trace import LatencyTrace
from falconryd.latency_trace import from_env as latency_trace_from_env
from falconryd.loop_watchdog import (
    BEAT_PERIOD_S,
    LoopWatchdog,
    StallMonitor,
    StreamMonitor,
    TimingFault,
    classify_stall,
    classify_tick,
)
from falconryd.preflight import Checklist, run_checks
from falconryd.radio.base import Backend, open_backend, parse_uri
from falconryd.safety.monitor import Action
from falconryd.scene import MocapFrame
from falconryd.setpoint import ActionKind, RadioAction
from falconryd.systemd import Notifier, watchdog_loop
from falconryd.ticker import Tick, Ticker

log = logging.getLogger("falconryd.daemon")

TEST_HOOKS_ENV = "FALCONRYD_TEST_HOOKS"  # "1" enables the hidden `_stall` control command
ACTION_TIMEOUT_S = 3.0
STATUS_PERIOD_S = 1.0
LAST_COMMAND_TIMEOUT_S = 1.0
TICK_SPIN_S = 0.0015  # see Ticker: sub-millisecond tick deadlines
# daemon.setpoint_trigger "frame": a setpoint is due a period after the last one, but a frame up
# to this fraction of a period early counts (120 Hz mocap must not halve a 50 Hz stream); the
# timer sends only when nothing went out for FRAME_FALLBACK_PERIODS (a mocap gap).
FRAME_EARLY_FRACTION = 0.2
FRAME_FALLBACK_PERIODS = 1.5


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
        self.flight_log_error: str | None = None  # why the log could not be opened
        self.recorder = self._open_recorder()
        scheme = parse_uri(cfg.radio.uri).scheme
        pose_rate = cfg.radio.mavlink_pose_rate_hz if scheme.startswith("mavlink") else None
        self.core = Core(cfg, recorder=self.recorder, pose_rate_hz=pose_rate)
        self.backend: Backend | None = None
        self.receiver: Any = None  # MocapReceiver, created in run() (needs a loop)
        self.tick = Ticker(1.0 / cfg.daemon.tick_hz, name="tick", clock=clock, spin_s=TICK_SPIN_S)
        self.stream = Ticker(1.0 / cfg.planner.setpoint_rate_hz, name="setpoint", clock=clock)
        self.control = ControlServer(
            cfg.daemon.control_socket, self._commands(), mode=cfg.daemon.socket_mode
        )
        self.ready = False
        self.exit_code = 0
        self.stop_reason: str | None = None
        self.failed: list[str] = []
        self._stop = asyncio.Event()
        self._force = asyncio.Event()
        self._actions: asyncio.Queue[RadioAction] = asyncio.Queue()
        self._stall_s = 0.0
        self._crash_task: str | None = None
        self._body_ids: dict[str, int] = {}
        self._signals = 0
        # FALCONRYD_LATENCY_TRACE (benchmarks): stamps of the newest frame ingested, and of
        # the last one a setpoint used (each frame is traced with the first setpoint after it).
        self.trace: LatencyTrace | None = latency_trace_from_env()
        self._newest_arrival_ns = 0
        self._traced_arrival_ns = 0
        # The daemon watches itself: loop stalls (and a thread that sees them while they
        # last), late ticks, a setpoint stream thinner than its rate.
        self.stall = StallMonitor()
        self.loop_watchdog: LoopWatchdog | None = None
        self.setpoint_gaps = StreamMonitor(1.0 / cfg.planner.setpoint_rate_hz)
        self._frame_setpoints = cfg.daemon.setpoint_trigger == "frame"
        self._next_frame_setpoint_s = -math.inf
        self._last_setpoint_s = -math.inf

    # ------------------------------------------------------------------ set-up

    def _open_recorder(self) -> Any:
        from falconryd.flightlog.recorder import Recorder

        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        path = Path(self.cfg.daemon.flightlog_dir) / f"flight-{stamp}-{os.getpid()}.mcap"
        try:
            rec = Recorder(path, background=True)  # chunk flushes off the loop
            # On the loop clock like every other channel (monotonic), with the wall-clock start.
            rec.write(
                "/run",
                self.clock(),
                run_msg(
                    self.cfg, backend=self.cfg.radio.uri, mode="daemon", version=__version__,
                    started_utc=stamp,
                ),
            )  # fmt: skip
        except (FalconrydError, OSError) as exc:
            self.flight_log_error = str(exc)
            log.error("flight log disabled: %s (daemon.flightlog_dir); 'start' is refused", exc)
            return None
        log.info("flight log: %s", path)
        return rec

    def _commands(self) -> dict[str, Callable[[dict[str, Any]], Any]]:
        cmds: dict[str, Callable[[dict[str, Any]], Any]] = {
            "status": lambda req: self.status(),
            "start": lambda req: self._flight_command("start"),
            "stop": lambda req: self._flight_command("stop"),
            "land": lambda req: self._flight_command("land"),
            "reset": lambda req: self._flight_command("reset"),
            "estop": lambda req: self._estop(),
            "preflight": lambda req: self.preflight().as_dict(),
        }
        if self.test_hooks:
            cmds["_stall"] = self._stall
            cmds["_crash"] = self._crash
        return cmds

    # ------------------------------------------------------------------ commands

    def _flight_command(self, name: str) -> dict[str, Any]:
        if name == "start":
            if self.stop_reason is not None:
                raise CommandError(f"refusing 'start': the daemon is stopping ({self.stop_reason})")
            if not self.ready:
                raise CommandError(
                    "refusing 'start': not ready (waiting for "
                    + " and ".join(self._waiting_for())
                    + ")"
                )
            if self.core.pilot.state in (FlightState.IDLE, FlightState.LANDED_ON_PALM):
                checklist = self.preflight()  # the flight log's own check is one of them
                if not checklist.passed:
                    raise CommandError(checklist.refusal())
        reply = self.core.command(name, self.clock())
        if not reply["ok"]:
            raise CommandError(reply["error"])
        log.info("operator: %s (%s → %s)", name, reply["prev"], reply["state"])
        return reply

    def _estop(self) -> dict[str, Any]:
        # Motors off first, whatever the state machine thinks; then latch ESTOP in the Pilot.
        sent = False
        if self.backend is not None:
            try:
                self.backend.emergency_stop()
                sent = True
            except Exception:
                log.exception("estop: the backend failed to send the emergency stop")
        reply = self.core.command("estop", self.clock())
        log.warning("operator: EMERGENCY STOP (sent=%s, state %s)", sent, reply["state"])
        return {**reply, "ok": True, "sent": sent, "note": reply.get("error")}

    async def _stall(self, req: dict[str, Any]) -> dict[str, Any]:
        """Test hook: the next tick hangs for `seconds` (the watchdog must notice)."""
        self._stall_s = float(req.get("seconds", 5.0))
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
        tel = self.backend.telemetry() if self.backend is not None else None
        log_error = flight_log_problem(self.recorder, self.flight_log_error)
        return run_checks(
            self.cfg,
            self.core.scene(now),
            tel,
            now,
            from_palm=self.core.pilot.state is FlightState.LANDED_ON_PALM,
            flightlog_error=log_error,
        )

    def _waiting_for(self) -> list[str]:
        out = []
        if self.receiver is None or not self.receiver.ready.is_set():
            out.append("mocap")
        if self.backend is None:
            out.append("radio")
        return out or ["nothing"]

    def status(self) -> dict[str, Any]:
        now = self.clock()
        st = self.core.status(now)
        checklist = self.preflight()
        st["preflight"] = checklist.as_dict()
        # `ready` means ready to start: connected, at rest where `start` is legal, and every
        # pre-flight check passes.
        state = self.core.pilot.state
        startable = state in (FlightState.IDLE, FlightState.LANDED_ON_PALM)
        ready = self.ready and startable and checklist.passed
        waiting = [] if self.ready else self._waiting_for()
        if self.ready and not startable:
            why = self.core.pilot.status().get("needs_reset")
            waiting = [f"the flight to end ({state.value}{': ' + why if why else ''})"]
            if state in (FlightState.ESTOP, FlightState.HALTED):
                waiting = [f"reset ({state.value}{': ' + why if why else ''})"]
        elif self.ready and not checklist.passed:
            waiting = ["pre-flight checks (" + ", ".join(c.key for c in checklist.failed) + ")"]
        st["daemon"] = {
            "version": __version__,
            "pid": os.getpid(),
            "uptime_s": round(now - self.started_s, 3),
            "ready": ready,
            "connected": self.ready,
            "waiting_for": waiting,
            "stopping": self.stop_reason,
            "failed_tasks": list(self.failed),
            "tick": self.tick.stats(),
            "setpoint_stream": self.stream.stats(),
            "tick_healthy": self.tick.healthy(now),
            "loop": {
                "stalls": self.stall.stalls,
                "max_stall_s": round(self.stall.max_stall_s, 4),
                "stalls_seen_by_thread": self.loop_watchdog.seen if self.loop_watchdog else 0,
                "setpoint_gaps": self.setpoint_gaps.gaps,
                "max_setpoint_gap_s": round(self.setpoint_gaps.max_gap_s, 4),
            },
            "radio_uri": self.cfg.radio.uri,
            "flight_log": None if self.recorder is None else str(self.recorder.path),
            "flight_log_error": (
                self.flight_log_error if self.recorder is None else self.recorder.failure
            ),
            "flight_log_lost": 0 if self.recorder is None else self.recorder.lost,
            "control": self.control.stats(),
        }
        st["mocap"] = None if self.receiver is None else self.receiver.stats(now)
        return st

    def _status_line(self) -> str:
        mocap = "none" if self.receiver is None else self.receiver.state
        radio = "connected" if self.backend is not None else "connecting"
        text = f"{self.core.pilot.state.value}; mocap {mocap}; radio {radio}"
        if self.stop_reason:
            text = f"stopping ({self.stop_reason}): " + text
        return text

    # ------------------------------------------------------------------ tasks

    def _on_frame(self, frame: MocapFrame) -> None:
        tr = self.trace
        start_ns = time.monotonic_ns() if tr is not None else 0
        pose = self.core.on_frame(frame)
        if tr is not None:
            self._newest_arrival_ns = int(frame.received_s * 1e9)
        if pose is not None and self.backend is not None:
            if tr is not None:
                tr.offer("pose", self._newest_arrival_ns, start_ns)
            self.backend.send_pose(*pose)
            if tr is not None:
                tr.withdraw("pose")
        if self._frame_setpoints and self.backend is not None:
            now = self.clock()
            if now >= self._next_frame_setpoint_s:
                period = self.stream.period_s
                self._next_frame_setpoint_s = max(
                    self._next_frame_setpoint_s + period, now + (1 - FRAME_EARLY_FRACTION) * period
                )
                try:
                    self._send_setpoint(now, start_ns)
                except BackendError:
                    # Leave it to the timer path, whose failure stops the daemon safely.
                    self._last_setpoint_s = -math.inf

    def _timing_fault(self, f: TimingFault) -> None:
        self.core.timing_fault(f.kind, f.action, f.reason, f.value, self.clock())

    async def _beat(self) -> None:
        """The loop's heartbeat: a gap between beats is a stall of the whole event loop."""
        while True:
            gap = self.stall.beat(self.clock())
            if gap is not None:
                self._timing_fault(classify_stall(gap))
            await asyncio.sleep(BEAT_PERIOD_S)

    async def _on_tick(self, tick: Tick) -> None:
        if self._stall_s > 0:
            stall, self._stall_s = self._stall_s, 0.0
            log.warning("test hook: stalling the tick for %.1f s", stall)
            await asyncio.sleep(stall)
        self._maybe_crash("tick")
        assert self.backend is not None
        late = classify_tick(tick.lateness_s, self.tick.period_s)
        if late is not None:
            self._timing_fault(late)
        for action in self.core.on_tick(tick.fired_s, self.backend.telemetry()):
            self._queue_action(action)

    def _queue_action(self, action: RadioAction) -> None:
        if action.kind is ActionKind.EMERGENCY_STOP and self.backend is not None:
            self.backend.emergency_stop()  # never behind a queue
            return
        self._actions.put_nowait(action)

    async def _perform_actions(self) -> None:
        assert self.backend is not None
        while True:
            action = await self._actions.get()
            try:
                await asyncio.wait_for(self.backend.perform(action), ACTION_TIMEOUT_S)
                log.info("radio: %s", action.kind.value)
            except (BackendError, TimeoutError) as exc:
                # A refused or unanswered action is a fault, never a success: the Pilot decides.
                why = str(exc) or "no answer in time"
                log.error("radio: %s failed: %s", action.kind.value, why)
                self.core.action_failed(action, why, self.clock())
            finally:
                self._actions.task_done()

    async def _drain_actions(self, timeout_s: float = ACTION_TIMEOUT_S) -> None:
        """Wait (bounded) until every queued action has been performed."""
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._actions.join(), timeout_s)

    def _on_setpoint(self, tick: Tick) -> None:
        if (
            self._frame_setpoints
            and tick.fired_s - self._last_setpoint_s < FRAME_FALLBACK_PERIODS * self.stream.period_s
        ):
            return  # frames are driving the stream
        self._send_setpoint(tick.fired_s, int(tick.fired_s * 1e9))

    def _send_setpoint(self, now: float, start_ns: int) -> None:
        self._last_setpoint_s = now
        sp = self.core.setpoint(now)
        if sp is None:
            self.setpoint_gaps.reset()  # the on-board commander flies: no stream to judge
        else:
            gap = self.setpoint_gaps.sent(now)
            if gap is not None and self.core.flying:
                self._timing_fault(TimingFault(
                    "setpoint_gap", Action.BRAKE,
                    f"no setpoint for {gap * 1000:.0f} ms (stream below its rate)", gap,
                ))  # fmt: skip
        if sp is not None and self.backend is not None:
            tr = self.trace
            if tr is not None and self._newest_arrival_ns != self._traced_arrival_ns:
                self._traced_arrival_ns = self._newest_arrival_ns
                tr.offer("setpoint", self._newest_arrival_ns, start_ns)
            self.backend.send_setpoint(sp)
            if tr is not None:
                tr.withdraw("setpoint")

    async def _radio(self) -> None:
        cfg = self.cfg.radio
        log.info("radio: connecting to %s", cfg.uri)
        async with open_backend(cfg.uri, cfg) as backend:
            if self.trace is not None:
                backend.trace = self.trace  # type: ignore[attr-defined]
            self.backend = backend
            log.info("radio: connected to %s", cfg.uri)
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._guard("tick", self.tick.run(self._on_tick)))
                    tg.create_task(self._guard("actions", self._perform_actions()))
                    tg.create_task(self._guard("setpoints", self.stream.run(self._on_setpoint)))
            finally:
                await self._last_safe_command()
                self.backend = None

    async def _ready(self) -> None:
        while self.receiver is None or self.backend is None:
            await asyncio.sleep(0.02)
        await self.receiver.ready.wait()
        self._sync_bodies()
        while self.backend is None:
            await asyncio.sleep(0.02)
        self.ready = True
        log.info("ready: mocap streaming, radio connected")
        self.notifier.ready(self._status_line())
        await asyncio.Event().wait()

    def _sync_bodies(self) -> None:
        ids = dict(self.receiver.body_ids) if self.receiver is not None else {}
        if ids != self._body_ids:
            self._body_ids = ids
            self.core.set_body_names(ids)
            log.info("mocap: bodies %s", self.core.role_ids)

    async def _status_loop(self) -> None:
        last = ""
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            self._maybe_crash("status")
            if self.receiver is not None and self.receiver.ready.is_set():
                self._sync_bodies()
            line = self._status_line()
            if line != last:
                self.notifier.status(line)
                last = line

    async def _supervisor(self) -> None:
        await self._stop.wait()
        self.notifier.stopping(f"stopping: {self.stop_reason}")
        log.info("stopping: %s", self.stop_reason)
        now = self.clock()
        if self.backend is not None and self.core.flying:
            for action in self.core.shutdown(now):
                self._queue_action(action)
            deadline = now + self.cfg.daemon.shutdown_timeout_s
            # Keep ticking (other tasks) until the drone is down, the time is up, or forced.
            while self.core.flying and self.backend is not None and self.clock() < deadline:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._force.wait(), 0.05)
                if self._force.is_set():
                    break
            if self.core.flying:
                log.warning("stopping with the drone still %s", self.core.pilot.state.value)
        elif self.backend is not None and self.core.pilot.state is FlightState.LANDED_ON_PALM:
            for action in self.core.shutdown(now):  # disarm on the palm
                self._queue_action(action)
        if self.backend is not None and not self._force.is_set():
            await self._drain_actions()  # the STOP_MOTORS / DISARM after touchdown
        raise _Shutdown

    async def _last_safe_command(self) -> None:
        """Leaving the radio: if anything may still fly, one on-board land in place."""
        b = self.backend
        if b is None or not self.core.flying:
            return
        fence_floor = self.cfg.safety.fence.min_m[2]
        action = RadioAction(
            ActionKind.LAND, height_m=fence_floor, duration_s=self.cfg.flight.landing_duration_s
        )
        try:
            await asyncio.wait_for(b.perform(action), LAST_COMMAND_TIMEOUT_S)
            log.warning("last safe command: on-board land in place sent")
        except Exception as exc:
            log.error("last safe command failed: %s", exc)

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
            if name in ("tick", "actions", "setpoints", "radio"):
                # No tick or no radio: nothing can land us from here but the backend itself.
                self.request_stop(f"task {name} failed: {exc!r}")
                raise
            self.request_stop(f"task {name} failed: {exc!r}")
            await asyncio.Event().wait()  # let the supervisor land us, then cancel

    @property
    def forced(self) -> bool:
        return self._force.is_set()

    def request_stop(self, reason: str) -> None:
        if self.stop_reason is None:
            self.stop_reason = reason
        self._stop.set()

    def _healthy(self, now: float) -> bool:
        """For the watchdog: the tick loop is healthy; before it first runs (connecting),
        the event loop running this check is the proof of life."""
        if self.tick.last_tick_s is None and self.tick.busy_since_s is None:
            return self.backend is None and self.stop_reason is None
        return self.tick.healthy(now)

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
        from falconryd.mocap.receiver import MocapReceiver

        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig.name)
        self.receiver = MocapReceiver(self.cfg.mocap, self._on_frame, clock=self.clock)
        self.loop_watchdog = LoopWatchdog(self.stall, clock=self.clock)
        self.loop_watchdog.start()
        self.notifier.status("starting: waiting for mocap and radio")
        log.info(
            "falconryd %s: mocap %s:%d, radio %s, control %s",
            __version__,
            self.cfg.mocap.server_address,
            self.cfg.mocap.command_port,
            self.cfg.radio.uri,
            self.cfg.daemon.control_socket,
        )
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._guard("control", self.control.serve()))
                tg.create_task(self._guard("mocap", self.receiver.run()))
                tg.create_task(self._guard("radio", self._radio()))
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
            if self.recorder is not None:
                with contextlib.suppress(Exception):
                    self.recorder.close()
            if self.trace is not None:
                self.trace.close()
            self.notifier.close()
        log.info("exit %d", self.exit_code)
        return self.exit_code


def run_daemon(cfg: Config) -> int:
    """Run the service until it is stopped; the process exit code."""
    daemon = Daemon(cfg)
    code = asyncio.run(daemon.run())
    if daemon.forced:
        # Forced: do not wait for library threads (cflib's link, executors) to wind down.
        logging.shutdown()
        os._exit(code)
    return code
