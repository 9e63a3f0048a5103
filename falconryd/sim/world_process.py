"""`falconryd world`: the simulated room as its own process, in real time, over real UDP.

One `World` (Flapper + scripted human + faults) stepped on the wall clock,
seen through a fake Motive (NatNet on UDP) and flown through two drone
endpoints: a Crazyflie speaking CRTP (what cflib's `udp://` driver talks
to) and a PX4-style vehicle speaking MAVLink 2. Both endpoints drive the
same Flapper; a run uses one of them.

When everything listens, one JSON line goes to stdout:

    {"ready": true, "natnet": ["127.0.0.1", 1510], "crtp": [...], "mavlink": [...],
     "t0_monotonic": ..., "scenario": "palm-landing", "seed": 0,
     "scenario_duration_s": 45.0, "duration_s": 75.0}

`t0_monotonic` is the world's time zero on the machine's monotonic clock
(the same clock in every process), so a driver can act at scenario times.
`duration_s` is when this world quits by itself (null: it runs until stopped).
SIGTERM or SIGINT ends the process cleanly (exit 0). On stderr it says when it
will quit and, at the end, when and why it did. A port already in use is one
line naming the port and what to do (`WorldError`), not a traceback.
At the end it prints a closing line on stdout:

    {"done": true, "world_lag_max_s": 0.004, "world_lag_events": 0, "t": 47.1,
     "motors_on": false, "locked": false, "position": [...], "touchdowns": [[12.3, "palm"]]}

The world steps on its own fixed grid (`PHYSICS_PERIOD_S`), whatever the
host does: a late wake-up catches up in the same fixed steps (recording the
truth at every 10 ms on the way), never in one big step. How late it woke is
measured on every step: `world_lag_max_s` is the worst, and a lag over
`LAG_WARN_S` is logged, so a run on a starved host is reported as what it is
(`sim/verdict.py` calls a run that lagged over 50 ms invalid).
"""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from falconryd.aio import wait_event
from falconryd.errors import FalconrydError
from falconryd.flightlog.recorder import Recorder
from falconryd.sim.crtp_vehicle import CrtpVehicle, serve_crtp
from falconryd.sim.mavlink_vehicle import MavlinkVehicle, serve_mavlink
from falconryd.sim.motive import MotiveServer, MotiveService, MotiveSettings
from falconryd.sim.scenarios import Scenario
from falconryd.sim.world import World

log = logging.getLogger("falconryd.world")
PHYSICS_PERIOD_S = 0.002  # the world's grid: the Flapper's physics step (firmware every 5th)
TRUTH_PERIOD_S = 0.01
LAG_WARN_S = 0.05  # behind the wall clock by more than this: say so (once a second at most)
END_MARGIN_S = 30.0  # by default the world outlives its scenario by this much, then quits


class WorldError(FalconrydError):
    """The world process cannot start (a port in use, an address it cannot bind)."""


def _listen_error(exc: OSError, what: str, host: str, port: int, flag: str) -> WorldError:
    """One operator sentence for a bind that failed."""
    if exc.errno == errno.EADDRINUSE:
        return WorldError(
            f"cannot listen for {what} on {host}:{port}: the port is already in use "
            f"(another `falconryd world`, or Motive?); stop it or choose another with {flag}"
        )
    return WorldError(f"cannot listen for {what} on {host}:{port}: {exc.strerror or exc}")


@dataclass
class WorldOptions:
    """How the world process listens and streams."""

    host: str = "127.0.0.1"
    natnet_port: int = 1510  # Motive's command port; data goes to natnet_port + 1
    crtp_port: int = 19850
    mavlink_port: int = 14560
    multicast: bool = False
    multicast_group: str = "239.255.42.99"
    natnet_version: tuple[int, int] = (4, 1)
    up_axis: str = "y"
    rate_hz: float = 120.0
    truth_log: Path | None = None
    # None: the scenario's duration + END_MARGIN_S; 0 or inf: until stopped
    duration_s: float | None = None
    mavlink_signing_key: bytes | None = None  # the MAVLink vehicle signs and checks signatures
    hold: bool = False  # serve, but keep the scenario at t = 0 until SIGUSR1 (a slow daemon)

    def run_for_s(self, scenario_s: float) -> float | None:
        """When the world quits by itself (s of world time), None: until stopped."""
        if self.duration_s is None:
            return scenario_s + END_MARGIN_S
        if self.duration_s <= 0 or self.duration_s == float("inf"):
            return None
        return self.duration_s


class WorldProcess:
    """The world on the wall clock, with its three UDP endpoints."""

    def __init__(self, scenario: Scenario, seed: int, options: WorldOptions) -> None:
        self.world = World(scenario, seed)
        self.options = options
        self.seed = seed
        self.t0 = time.monotonic()
        self.recorder = Recorder(options.truth_log) if options.truth_log else None
        self._k = 0  # grid steps done: world time is k · PHYSICS_PERIOD_S
        self._truth_every = round(TRUTH_PERIOD_S / PHYSICS_PERIOD_S)
        self.lag_max_s = 0.0
        self.lag_events = 0  # wake-ups later than LAG_WARN_S
        # The worst lag of each episode of wake-ups later than LAG_WARN_S in a row: a
        # deliberate stall is one episode, and a starved host beside it is another.
        self.lag_episodes: list[float] = []
        self._in_episode = False
        self.measuring = False  # set once the endpoints listen (the ready line)
        self.held = options.hold
        self.offset = 0.0  # the endpoints' clock when the scenario's time began (SIGUSR1)
        self._lag_warned = -math.inf
        # [t, height, drop]: motors stopped in the air, `drop` above what it falls onto (the
        # palm touchdown stops them a centimetre or two above the palm, on purpose)
        self.motor_cuts: list[list[float]] = []
        # The vehicles' own logic (PX4's offboard-loss failsafe, the emergency-stop watchdog),
        # run on the grid while the world catches up after a stall (endpoint time).
        self.supervisors: list[Callable[[float], None]] = []
        # The endpoints' `receive_pending`: before the world steps, what waits in their sockets
        # reaches the vehicles at its arrival time (a stall is the simulator's, not a radio
        # silence: the radio did not stop because this process did).
        self.inbound: list[Callable[[], None]] = []
        self._taking = False

    def clock(self) -> float:
        """World time (s since t0)."""
        return time.monotonic() - self.t0

    def world_t(self, t: float) -> float:
        """Scenario time at endpoint time t (0 while held)."""
        return 0.0 if self.held else max(0.0, t - self.offset)

    def release(self) -> None:
        """Start the scenario's time now (SIGUSR1 in `--hold`); say so on stdout."""
        if not self.held:
            return
        self.offset = self.clock()
        self.held = False
        self.measuring = True
        msg = {"started": True, "t0_monotonic": self.t0 + self.offset}
        print(json.dumps(msg), file=self._out, flush=True)

    def advance(self, t: float) -> None:
        """Step the world on its grid up to endpoint time t (scenario time t − offset),
        recording truth every 10 ms; measure the lag. Datagrams waiting in the endpoints'
        sockets are delivered first, each after the world stepped to its arrival time."""
        if self.held:
            return  # the drone rests, the user waits: nothing moves before the scenario starts
        if self._taking:  # an endpoint delivering a datagram steps the world to its arrival
            self._step_to(t - self.offset)
            return
        # Against the wall clock too: a datagram's arrival (t) may be well before now, and a
        # world catching up from a stall must not look on time because of it.
        self._measure_lag(max(t, self.clock()) - self.offset)
        self._taking = True
        try:
            for receive_pending in self.inbound:
                receive_pending()
        finally:
            self._taking = False
        self._step_to(t - self.offset)

    def _measure_lag(self, t: float) -> None:
        """How late the host let the world run, before it catches up (scenario time t)."""
        if math.floor(t / PHYSICS_PERIOD_S + 1e-9) <= self._k:
            self._in_episode = False  # on time
            return
        # Due at (k+1)·P, stepped now at t: how late the host let the world run (counted
        # from the ready line on: opening the endpoints is not the world running late).
        lag = t - (self._k + 1) * PHYSICS_PERIOD_S
        if self.measuring:
            self.lag_max_s = max(self.lag_max_s, lag)
        if self.measuring:
            late = lag > LAG_WARN_S
            if late and self._in_episode:
                self.lag_episodes[-1] = max(self.lag_episodes[-1], lag)
            elif late:
                self.lag_episodes.append(lag)
            self._in_episode = late
        if self.measuring and lag > LAG_WARN_S:
            self.lag_events += 1
            if t - self._lag_warned >= 1.0:
                self._lag_warned = t
                log.warning(
                    "world: %.0f ms behind the wall clock at t=%.2f s (host starved)", lag * 1e3, t
                )

    def _step_to(self, t: float) -> None:
        """Step on the grid up to scenario time t, truth every 10 ms, the vehicles' own logic
        at each stop of a catch-up."""
        k_end = math.floor(t / PHYSICS_PERIOD_S + 1e-9)
        f = self.world.flapper
        while self._k < k_end:
            # Next stop: the next truth sample or the end, whichever comes first (fixed steps).
            k = min(k_end, (self._k // self._truth_every + 1) * self._truth_every)
            tk = k * PHYSICS_PERIOD_S
            was_on = f.motors_on
            self.world.step_to(tk)
            self._k = k
            if k < k_end:  # catching up: the vehicles' logic at this instant too (the last
                for supervise in self.supervisors:  # step is followed by their regular poll)
                    supervise(tk + self.offset)
            if was_on and not f.motors_on and f.flying:
                self.motor_cuts.append([round(tk, 3), round(f.pz, 3), round(f.drop_height(), 3)])
            if self.recorder is not None and k % self._truth_every == 0:
                self.recorder.write("/truth", tk, self.world.truth(tk))

    def report(self) -> dict[str, Any]:
        """The closing JSON line: lag, and how the world ended."""
        f = self.world.flapper
        return {
            "done": True,
            "t": round(self.world.t, 3),
            "t0_monotonic": self.t0 + self.offset,
            "world_lag_max_s": round(self.lag_max_s, 4),
            "world_lag_events": self.lag_events,
            "world_lag_episodes_s": sorted(map(self._ms, self.lag_episodes), reverse=True)[:5],
            "motors_on": f.motors_on,
            "locked": f.locked,
            "position": [f.px, f.py, f.pz],
            "touchdowns": [[round(t, 3), w] for t, w in self.world.touchdowns],
            "flapper_events": [[round(t, 3), e] for t, e in f.events],
            "motor_cuts_in_air": self.motor_cuts,
        }

    @staticmethod
    def _ms(x: float) -> float:
        return round(x, 4)

    def _samples(self, t: float) -> list[Any]:
        self.advance(t)
        return self.world.mocap_samples(self.world_t(t))

    async def run(self, ready_out: Any = sys.stdout) -> int:
        o = self.options
        sc = self.world.scenario
        motive = MotiveService(
            MotiveServer(
                MotiveSettings(
                    version=o.natnet_version, up_axis=o.up_axis,  # type: ignore[arg-type]
                    rate_hz=o.rate_hz, multicast=o.multicast, multicast_group=o.multicast_group,
                    command_port=o.natnet_port, data_port=o.natnet_port + 1,
                )
            ),
            self._samples,
            clock=self.clock,
            drop=lambda t: self.world.mocap_frame_lost(self.world_t(t)),
            delay=lambda t: self.world.link_delay("mocap", self.world_t(t)),
            host=o.host,
        )  # fmt: skip
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        signals: list[str] = []  # before the ready line: a driver may signal right after it
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, lambda sig=sig: (signals.append(sig.name), stop.set()))
        self._out = ready_out
        loop.add_signal_handler(signal.SIGUSR1, self.release)
        try:
            await motive.start()
        except OSError as exc:
            await motive.close()
            raise _listen_error(exc, "NatNet", o.host, o.natnet_port, "--natnet-port") from None
        crtp_vehicle = CrtpVehicle(self.world.flapper)
        mav_vehicle = MavlinkVehicle(self.world.flapper, signing_key=o.mavlink_signing_key)
        self.supervisors = [crtp_vehicle.supervise, mav_vehicle.supervise]
        try:
            crtp = await serve_crtp(crtp_vehicle, o.host, o.crtp_port, self.clock, self.advance)
        except OSError as exc:
            await motive.close()
            raise _listen_error(exc, "CRTP", o.host, o.crtp_port, "--crtp-port") from None
        try:
            mav = await serve_mavlink(
                mav_vehicle, o.host, o.mavlink_port,
                clock=self.clock, step=self.advance,
            )  # fmt: skip
        except OSError as exc:
            await motive.close()
            await crtp.close()
            raise _listen_error(exc, "MAVLink", o.host, o.mavlink_port, "--mavlink-port") from None
        self.inbound = [crtp.receive_pending, mav.receive_pending]
        duration = o.run_for_s(sc.duration_s)
        ready = {
            "ready": True,
            "natnet": list(motive.command_address),
            "crtp": list(crtp.address),
            "mavlink": list(mav.address),
            "multicast": o.multicast,
            "mavlink_signed": o.mavlink_signing_key is not None,
            "t0_monotonic": self.t0,
            "scenario": sc.name,
            "seed": self.seed,
            "scenario_duration_s": sc.duration_s,
            "duration_s": duration,
        }
        self.advance(self.clock())  # catch up the set-up time, then every lag counts
        self.measuring = not self.held
        print(json.dumps(ready), file=ready_out, flush=True)
        print(f"world: {self._plan(duration)}", file=sys.stderr, flush=True)
        end = float("inf") if duration is None else duration
        try:
            while not stop.is_set() and self.world_t(self.clock()) < end:
                t = self.clock()
                self.advance(t)
                silent = self.world.radio_silent(self.world_t(t))
                crtp.silent = silent
                mav.paused = silent
                # Wake at the next grid point (absolute, so sleeps never drift). Held, the
                # grid does not move: wait a period, or this loop would spin a core (at the
                # raised priority the runner gives the world, starving the daemon's start).
                due = (self._k + 1) * PHYSICS_PERIOD_S + self.offset
                if self.held:
                    due = self.clock() + PHYSICS_PERIOD_S
                await wait_event(stop, due - self.clock())
        finally:
            await motive.close()
            await crtp.close()
            await mav.close()
            if self.recorder is not None:
                self.recorder.close()
            print(json.dumps(self.report()), file=ready_out, flush=True)
        why = signals[0] if signals else self._why(duration)
        print(f"world: quit at {self.clock():.1f} s: {why}", file=sys.stderr, flush=True)
        return 0

    def _plan(self, duration: float | None) -> str:
        sc = self.world.scenario
        head = f"scenario {sc.name!r} ({sc.duration_s:g} s), seed {self.seed}; "
        if duration is None:
            return head + "running until stopped (Ctrl-C or SIGTERM)"
        return head + f"will quit at {duration:g} s ({self._why(duration)}; Ctrl-C stops it sooner)"

    def _why(self, duration: float | None) -> str:
        if self.options.duration_s is None:
            return f"the scenario's end + {END_MARGIN_S:g} s; --duration 0 runs until stopped"
        return f"--duration {self.options.duration_s:g}"


def run_world(scenario: Scenario, seed: int, options: WorldOptions) -> int:
    """Run the world process until its end, SIGTERM or SIGINT."""
    return asyncio.run(WorldProcess(scenario, seed, options).run())
