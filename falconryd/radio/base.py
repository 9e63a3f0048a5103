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

Each backend keeps its wire logic in a sans-IO protocol object (a
`RadioProtocol`) that turns setpoints, poses and actions into datagrams and
datagrams into telemetry; the Station drives that object in both drivers.
One `BackendRow` per backend names its URI schemes, protocol, transport
adapter, simulated vehicle, pose rate and connect-time parameters: every
driver picks a backend from this table and nowhere else.
"""

from __future__ import annotations

import abc
import enum
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol
from urllib.parse import SplitResult, urlsplit

from falconryd.errors import BackendError
from falconryd.geometry import Quat, Vec
from falconryd.latency_trace import LatencyTrace
from falconryd.setpoint import RadioAction, Setpoint, Telemetry

if TYPE_CHECKING:
    from falconryd.config import RadioSettings


class Lane(enum.Enum):
    """How a transport queues a radio datagram."""

    URGENT = "urgent"  # ahead of everything (emergency stop)
    ORDERED = "ordered"  # in order: keep-alives, parameters, polls
    # In order, and it supersedes a setpoint still queued from before it: a setpoint sent
    # after a stop, a land or a take-off hand-over would take the vehicle back (the
    # firmware obeys the newest streamed setpoint: motors on again on the palm).
    ACTION = "action"
    SETPOINT = "setpoint"  # a stream: only the newest counts
    POSE = "pose"  # a stream: only the newest counts


# A datagram from the vehicle, and what the protocol's `receive` said of it (MAVLink: how many
# messages came from the target system, what may bind a listening link).
Deliver = Callable[[bytes, float], int | None]


class Backend(abc.ABC):
    """A link to one drone. Use as `async with open_backend(uri, settings) as backend:`.

    Standalone (no `protocol` given) the backend owns its protocol and polls
    it itself. Inside the daemon it is only the transport adapter of the
    Station's protocol: `protocol` is the Station's, `on_datagram(data, now)`
    hands what the vehicle sends to the Station, `transmit(data, lane)`
    sends the Station's datagrams, and the Station polls.
    """

    def __init__(
        self,
        uri: SplitResult,
        settings: RadioSettings,
        *,
        protocol: RadioProtocol | None = None,
        on_datagram: Deliver | None = None,
    ) -> None:
        self.uri = uri
        self.settings = settings
        self.owns_protocol = protocol is None
        self.on_datagram = on_datagram
        self.trace: LatencyTrace | None = None  # set by the daemon when tracing latency

    @classmethod
    @abc.abstractmethod
    def make_protocol(cls, uri: SplitResult, settings: RadioSettings) -> RadioProtocol:
        """This backend's protocol as `settings` configure it (reads key files if any)."""

    @abc.abstractmethod
    def transmit(self, data: bytes, lane: Lane) -> None:
        """Send one datagram the protocol built (non-blocking; dropped while not connected)."""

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


class RadioProtocol(Protocol):
    """The sans-IO wire logic of one backend: `CrtpProtocol` and `MavlinkProtocol` both are one.

    Every call takes `now` and returns the datagrams to send; nothing blocks
    or touches a socket. Errors on the way out are `BackendError`; a bad
    datagram on the way in is counted in the telemetry, never raised.
    `next_deadline()` is when `poll` must next run (aioquic's `get_timer()`):
    keep-alives, retries, link-loss detection.
    """

    position_gain_per_s: float  # the vehicle's position-loop gain, for the setpoint gate

    @classmethod
    def from_settings(cls, settings: RadioSettings) -> RadioProtocol: ...

    def setpoint(self, sp: Setpoint, now: float) -> list[bytes]: ...
    def pose(
        self, position: Vec, quaternion: Quat, timestamp_s: float, now: float
    ) -> list[bytes]: ...
    def action(self, a: RadioAction, now: float) -> list[bytes]: ...
    def emergency_stop(self, now: float) -> list[bytes]: ...
    def configure(self, params: Mapping[str, float], now: float) -> list[bytes]: ...
    def start_telemetry(self, log_toc: Mapping[str, int], now: float) -> list[bytes]: ...
    def poll(self, now: float) -> list[bytes]: ...
    def next_deadline(self) -> float: ...
    def receive(self, datagram: bytes, now: float) -> int | None: ...
    def telemetry(self) -> Telemetry: ...
    def busy(self) -> bool: ...


BackendName = Literal["crazyradio", "mavlink"]


@dataclass(frozen=True, slots=True)
class BackendRow:
    """One backend: everything a driver needs to pick, build and simulate it."""

    name: BackendName
    schemes: tuple[str, ...]  # URI schemes that select it
    protocol: str  # "module:Class" of its RadioProtocol
    transport: str  # "module:Class" of its asyncio Backend (the transport adapter)
    vehicle: str  # "module:Class" of the simulated vehicle that answers it
    sim_scheme: str  # the URI scheme `falconryd world` serves it on
    extra: str | None  # pip extra providing the transport's dependency
    pose_rate_hz: Callable[[RadioSettings], float]  # mocap pose forwarding rate
    params: Callable[[RadioSettings], dict[str, float]]  # vehicle parameters written on connect

    def protocol_class(self) -> type[RadioProtocol]:
        cls: type[RadioProtocol] = _load(self.protocol, self)
        return cls

    def transport_class(self) -> type[Backend]:
        cls: type[Backend] = _load(self.transport, self)
        return cls

    def vehicle_class(self) -> type[object]:
        cls: type[object] = _load(self.vehicle, self)
        return cls


def _crazyflie_params(s: RadioSettings) -> dict[str, float]:
    from falconryd.radio.crtp import crazyflie_params

    return {p.name: p.value for p in crazyflie_params(s.crazyflie)}


def _mavlink_params(s: RadioSettings) -> dict[str, float]:
    # EKF2's external-vision noise: the same mocap noise figures the Crazyflie gets.
    return {
        "EKF2_EVP_NOISE": s.crazyflie.ext_pos_std_dev,
        "EKF2_EVA_NOISE": s.crazyflie.ext_quat_std_dev,
    }


BACKEND_ROWS: tuple[BackendRow, ...] = (
    BackendRow(
        name="crazyradio",
        schemes=("radio", "udp"),
        protocol="falconryd.radio.crtp:CrtpProtocol",
        transport="falconryd.radio.crazyradio:CrazyradioBackend",
        vehicle="falconryd.sim.crtp_vehicle:CrtpVehicle",
        sim_scheme="udp",
        extra="crazyradio",
        pose_rate_hz=lambda s: s.pose_rate_hz,
        params=_crazyflie_params,
    ),
    BackendRow(
        name="mavlink",
        schemes=("mavlink+udp", "mavlink+serial"),
        protocol="falconryd.radio.mavlink_protocol:MavlinkProtocol",
        transport="falconryd.radio.mavlink:MavlinkBackend",
        vehicle="falconryd.sim.mavlink_vehicle:MavlinkVehicle",
        sim_scheme="mavlink+udp",
        extra=None,
        pose_rate_hz=lambda s: s.mavlink_pose_rate_hz,
        params=_mavlink_params,
    ),
)
BACKENDS: dict[str, BackendRow] = {scheme: row for row in BACKEND_ROWS for scheme in row.schemes}
BACKENDS_BY_NAME: dict[str, BackendRow] = {row.name: row for row in BACKEND_ROWS}


def _load(ref: str, row: BackendRow) -> Any:
    module_name, _, attr = ref.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        hint = f" (pip install 'falconryd[{row.extra}]')" if row.extra else ""
        raise BackendError(f"the {row.name} backend needs {exc.name or exc}{hint}") from exc
    return getattr(module, attr)


def backend_name(uri: str) -> str | None:
    """'crazyradio' or 'mavlink' (as `falconryd sim --backend` names them); None if unknown."""
    row = BACKENDS.get(urlsplit(uri).scheme)
    return row.name if row else None


def parse_uri(uri: str) -> SplitResult:
    """Split a backend URI; BackendError if it has no known scheme."""
    parts = urlsplit(uri)
    if parts.scheme not in BACKENDS:
        known = ", ".join(f"{s}://" for s in BACKENDS)
        raise BackendError(f"radio.uri {uri!r}: unknown scheme {parts.scheme!r}; known: {known}")
    return parts


def backend_row(uri: str) -> BackendRow:
    """The registry row of `uri`'s scheme; BackendError if unknown."""
    return BACKENDS[parse_uri(uri).scheme]


def backend_class(uri: str) -> type[Backend]:
    """The Backend class for `uri`, imported now; BackendError naming the missing extra."""
    row = backend_row(uri)
    try:
        return row.transport_class()
    except BackendError as exc:
        raise BackendError(f"radio.uri {uri!r}: {exc}") from exc


def open_backend(
    uri: str,
    settings: RadioSettings,
    *,
    protocol: RadioProtocol | None = None,
    on_datagram: Deliver | None = None,
) -> Backend:
    """The backend for `uri`, not yet connected: `async with open_backend(...) as b:`."""
    return backend_class(uri)(parse_uri(uri), settings, protocol=protocol, on_datagram=on_datagram)
