"""The radio backend interface and the URI registry.

A backend is chosen by URI scheme and imported only when chosen, so that
optional dependencies stay optional (python-can's interface table):

    radio://0/80/2M/E7E7E7E7E7   Crazyradio dongle, via cflib
    udp://HOST:PORT              Crazyflie CRTP over UDP (cflib's udp driver; the simulator)
    mavlink+udp://HOST:PORT      MAVLink 2 over UDP (PX4 / the simulator)
    mavlink+serial:///dev/ttyACM0?baud=921600

A backend's lifetime is an `async with`: entering connects (with a
timeout) and configures the vehicle; leaving closes the link and ends the
backend's own tasks. Streaming calls (`send_setpoint`, `send_pose`) never
block: they queue the newest datagram and return.

Each backend keeps its wire logic in a sans-IO protocol object that turns
setpoints, poses and actions into datagrams and datagrams into telemetry;
the lockstep simulation drives that object directly on simulated time.
"""

from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import SplitResult, urlsplit

from falconryd.errors import BackendError
from falconryd.geometry import Quat, Vec
from falconryd.setpoint import RadioAction, Setpoint

if TYPE_CHECKING:
    from falconryd.config import RadioSettings


@dataclass(slots=True)
class Telemetry:
    """What a backend knows of its vehicle and link, for `status` and the safety monitor."""

    connected: bool = False
    last_rx_s: float | None = None  # loop time of the last datagram from the vehicle
    link_quality: float | None = None  # 0..1 where the link reports it
    # The vehicle's answers to what we send (CRTP supervisor replies, MAVLink TIMESYNC/ACKs):
    # the uplink's health, which incoming telemetry alone cannot show.
    last_ack_s: float | None = None
    ack_quality: float | None = None  # 0..1, share of our probes answered (recent)
    battery_v: float | None = None
    state: str = "disconnected"  # backend-specific words: "disarmed", "armed", "flying", "locked"
    position: Vec | None = None  # the vehicle's own position estimate, world frame
    counters: dict[str, int] = field(default_factory=dict)  # setpoints_sent, poses_sent, ...
    last_error: str | None = None

    def age(self, now: float) -> float:
        """Seconds since anything was heard from the vehicle (inf if never)."""
        return float("inf") if self.last_rx_s is None else now - self.last_rx_s

    def ack_age(self, now: float) -> float:
        """Seconds since the vehicle last answered a request of ours (inf if never)."""
        return float("inf") if self.last_ack_s is None else now - self.last_ack_s


class Backend(abc.ABC):
    """A link to one drone. Use as `async with open_backend(uri, settings) as backend:`."""

    def __init__(self, uri: SplitResult, settings: RadioSettings) -> None:
        self.uri = uri
        self.settings = settings

    async def __aenter__(self) -> Backend:
        await self.connect()
        try:
            await self.configure()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @abc.abstractmethod
    async def connect(self) -> None:
        """Open the link; BackendError after `settings.connect_timeout_s`."""

    @abc.abstractmethod
    async def configure(self) -> None:
        """Set estimator, controller, gains and external-pose std devs from the settings."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Close the link and end the backend's tasks."""

    @abc.abstractmethod
    async def perform(self, action: RadioAction) -> None:
        """Arm, take off, land, stop motors or emergency-stop; raises BackendError on refusal."""

    @abc.abstractmethod
    def emergency_stop(self) -> None:
        """Cut the motors now, without awaiting anything (sent ahead of everything else)."""

    @abc.abstractmethod
    def send_setpoint(self, setpoint: Setpoint) -> None:
        """Stream one setpoint (non-blocking)."""

    @abc.abstractmethod
    def send_pose(self, position: Vec, quaternion: Quat, timestamp_s: float) -> None:
        """Forward the drone's mocap pose to its on-board estimator (non-blocking)."""

    @abc.abstractmethod
    def telemetry(self) -> Telemetry:
        """The backend's current view of vehicle and link."""


# scheme -> (module, class, pip extra that provides its dependency or None)
BACKENDS: dict[str, tuple[str, str, str | None]] = {
    "radio": ("falconryd.radio.crazyradio", "CrazyradioBackend", "crazyradio"),
    "udp": ("falconryd.radio.crazyradio", "CrazyradioBackend", "crazyradio"),
    "mavlink+udp": ("falconryd.radio.mavlink", "MavlinkBackend", None),
    "mavlink+serial": ("falconryd.radio.mavlink", "MavlinkBackend", None),
}


def parse_uri(uri: str) -> SplitResult:
    """Split a backend URI; BackendError if it has no known scheme."""
    parts = urlsplit(uri)
    if parts.scheme not in BACKENDS:
        known = ", ".join(f"{s}://" for s in BACKENDS)
        raise BackendError(f"radio.uri {uri!r}: unknown scheme {parts.scheme!r}; known: {known}")
    return parts


def backend_class(uri: str) -> type[Backend]:
    """The Backend class for `uri`, imported now; BackendError naming the missing extra."""
    parts = parse_uri(uri)
    module_name, class_name, extra = BACKENDS[parts.scheme]
    try:
        module: Any = importlib.import_module(module_name)
    except ImportError as exc:
        hint = f" (pip install 'falconryd[{extra}]')" if extra else ""
        raise BackendError(
            f"radio.uri {uri!r}: the {parts.scheme}:// backend needs {exc.name or exc}{hint}"
        ) from exc
    return getattr(module, class_name)


def open_backend(uri: str, settings: RadioSettings) -> Backend:
    """The backend for `uri`, not yet connected: `async with open_backend(...) as b:`."""
    return backend_class(uri)(parse_uri(uri), settings)
