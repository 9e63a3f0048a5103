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
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from falconryd.errors import FalconrydError
from falconryd.flightlog.recorder import Recorder
from falconryd.sim.crtp_vehicle import CrtpVehicle, serve_crtp
from falconryd.sim.mavlink_vehicle import MavlinkVehicle, serve_mavlink
from falconryd.sim.motive import MotiveServer, MotiveService, MotiveSettings
from falconryd.sim.scenarios import Scenario
from falconryd.sim.world import World

log = logging.getLogger("falconryd.world")
PHYSICS_PERIOD_S = 0.002
TRUTH_PERIOD_S = 0.01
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
        self._next_truth = 0.0

    def clock(self) -> float:
        """World time (s since t0)."""
        return time.monotonic() - self.t0

    def advance(self, t: float) -> None:
        """Step the world to t; record truth on its 100 Hz grid."""
        if t <= self.world.t:
            return
        self.world.step_to(t)
        if self.recorder is not None and t >= self._next_truth:
            self.recorder.write("/truth", t, self.world.truth(t))
            self._next_truth = max(self._next_truth + TRUTH_PERIOD_S, t)

    def _samples(self, t: float) -> list[Any]:
        self.advance(t)
        return self.world.mocap_samples(t)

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
            drop=self.world.mocap_frame_lost,
            delay=lambda t: self.world.link_delay("mocap", t),
            host=o.host,
        )  # fmt: skip
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        signals: list[str] = []  # before the ready line: a driver may signal right after it
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, lambda sig=sig: (signals.append(sig.name), stop.set()))
        try:
            await motive.start()
        except OSError as exc:
            await motive.close()
            raise _listen_error(exc, "NatNet", o.host, o.natnet_port, "--natnet-port") from None
        try:
            crtp = await serve_crtp(
                CrtpVehicle(self.world.flapper), o.host, o.crtp_port, self.clock, self.advance
            )
        except OSError as exc:
            await motive.close()
            raise _listen_error(exc, "CRTP", o.host, o.crtp_port, "--crtp-port") from None
        try:
            mav = await serve_mavlink(
                MavlinkVehicle(self.world.flapper, signing_key=o.mavlink_signing_key),
                o.host, o.mavlink_port,
                clock=self.clock, step=self.advance,
            )  # fmt: skip
        except OSError as exc:
            await motive.close()
            await crtp.close()
            raise _listen_error(exc, "MAVLink", o.host, o.mavlink_port, "--mavlink-port") from None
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
        print(json.dumps(ready), file=ready_out, flush=True)
        print(f"world: {self._plan(duration)}", file=sys.stderr, flush=True)
        end = float("inf") if duration is None else duration
        try:
            while not stop.is_set() and self.clock() < end:
                t = self.clock()
                self.advance(t)
                silent = self.world.radio_silent(t)
                crtp.silent = silent
                mav.paused = silent
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), PHYSICS_PERIOD_S)
        finally:
            await motive.close()
            await crtp.close()
            await mav.close()
            if self.recorder is not None:
                self.recorder.close()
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
