"""MAVLink 2 backend (PX4-style vehicles): `MavlinkProtocol` inside asyncio transports.

URIs:
    mavlink+udp://HOST:PORT        send to the vehicle at HOST:PORT (it answers the sender)
    mavlink+udp://:PORT            listen on PORT; answer the first peer whose packet is from
                                   the vehicle's system id (and correctly signed when signing
                                   is on), then only that peer (PX4 SITL)
    mavlink+serial:///dev/ttyACM0?baud=921600   (pyserial, imported only here)

The protocol object holds all the wire logic; this module only moves bytes
and time: one task polls it when its `next_deadline()` comes (heartbeat,
command retries, OFFBOARD requests, link health), datagrams are fed to it as
they arrive, and `perform` awaits the COMMAND_ACK of what it sent. The
signing key comes from the file `radio.signing_key_file` names.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any
from urllib.parse import SplitResult, parse_qs

from pymavlink.dialects.v20 import common as mavlink2

from falconryd.aio import wait_event
from falconryd.errors import BackendError
from falconryd.geometry import Quat, Vec
from falconryd.latency_trace import Tag
from falconryd.radio import mavlink_codec as mc
from falconryd.radio.base import BACKENDS_BY_NAME, Backend, Deliver, Lane, RadioProtocol
from falconryd.radio.mavlink_codec import read_signing_key
from falconryd.radio.mavlink_protocol import MavlinkProtocol
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, Telemetry

if TYPE_CHECKING:
    from falconryd.config import RadioSettings

log = logging.getLogger(__name__)
M = mavlink2
POLL_MAX_WAIT_S = 0.02
ACK_WAIT_S = 3.0  # outer bound; the protocol itself gives up after its retries
PARAM_WAIT_S = 2.0

_ACTION_COMMANDS: dict[ActionKind, int] = {
    ActionKind.ARM: M.MAV_CMD_COMPONENT_ARM_DISARM,
    ActionKind.DISARM: M.MAV_CMD_COMPONENT_ARM_DISARM,
    ActionKind.STOP_MOTORS: M.MAV_CMD_COMPONENT_ARM_DISARM,
    ActionKind.TAKEOFF: M.MAV_CMD_NAV_TAKEOFF,
    ActionKind.LAND: M.MAV_CMD_NAV_LAND,
    ActionKind.EMERGENCY_STOP: M.MAV_CMD_DO_FLIGHTTERMINATION,
}


class _Udp(asyncio.DatagramProtocol):
    def __init__(self, backend: MavlinkBackend) -> None:
        self.backend = backend

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.backend._on_bytes(data, addr)

    def error_received(self, exc: Exception) -> None:
        # e.g. ECONNREFUSED when nothing listens yet: counted; the link timeout reports it.
        self.backend.proto.counters[f"udp_error_{type(exc).__name__}"] += 1


class MavlinkBackend(Backend):
    """A PX4-style vehicle over MAVLink 2 (see the module docstring)."""

    def __init__(
        self,
        uri: SplitResult,
        settings: RadioSettings,
        *,
        protocol: RadioProtocol | None = None,
        on_datagram: Deliver | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(uri, settings, protocol=protocol, on_datagram=on_datagram)
        self.clock = clock
        proto = protocol if protocol is not None else self.make_protocol(uri, settings)
        if not isinstance(proto, MavlinkProtocol):
            raise BackendError(f"radio.uri {uri.geturl()!r}: needs a MavlinkProtocol")
        self.proto = proto
        self.proto.on_command_result = self._on_command_result
        self._transport: asyncio.DatagramTransport | None = None
        self._serial: Any = None
        self._remote: tuple[str, int] | None = None
        self._listening = False  # mavlink+udp://:PORT: the peer is learned, see _on_bytes
        self._task: asyncio.Task[None] | None = None
        self._waiters: dict[int, list[asyncio.Future[int | None]]] = {}
        self._heard = asyncio.Event()
        self._changed = asyncio.Event()
        self._was_connected = False

    @classmethod
    def make_protocol(cls, uri: SplitResult, settings: RadioSettings) -> MavlinkProtocol:
        """The protocol for `uri`: reads the signing key file `radio.signing_key_file` names."""
        key = read_signing_key(settings.signing_key_file) if settings.signing_key_file else None
        return MavlinkProtocol.from_settings(
            settings, signing_key=key, stream=uri.scheme == "mavlink+serial"
        )

    # ------------------------------------------------------------------ transport

    def _now(self) -> float:
        return self.clock()

    def _on_bytes(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        if self._listening and self._remote is not None and addr != self._remote:
            self.proto.counters["rx_not_bound_peer"] += 1  # bound: nobody else is heard
            return
        now = self._now()
        # Through the Station when it owns the protocol (it returns what the protocol said).
        if self.on_datagram is not None:
            accepted = self.on_datagram(data, now)
        else:
            accepted = self.proto.receive(data, now)
        if self._listening and self._remote is None and addr is not None:
            if accepted:
                # Listening: bind the first peer that sent a well-formed packet from the
                # expected system (correctly signed when signing is on). Junk never binds.
                self._remote = addr
                log.info(
                    "MAVLink: bound to %s:%d (first %s packet from system %d)",
                    addr[0], addr[1], "signed" if self.proto.codec.signed else "valid",
                    self.proto.target_system,
                )  # fmt: skip
            else:
                self.proto.counters["rx_unbound_rejected"] += 1
        if self.proto.counters.get("heartbeats_rx"):
            self._heard.set()
        self._changed.set()

    def _send(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            if self._serial is not None:
                try:
                    self._serial.write(d)
                except Exception as exc:  # a serial error must not escape a streaming call
                    self.proto.counters["serial_write_errors"] += 1
                    self.proto.tel.last_error = f"serial write: {exc}"
            elif self._remote is not None and self._transport and not self._transport.is_closing():
                self._transport.sendto(d, self._remote)

    async def connect(self) -> None:
        loop = asyncio.get_running_loop()
        uri = self.uri
        where = uri.geturl()
        if uri.scheme == "mavlink+udp":
            host, port = uri.hostname or "", uri.port
            if port is None:
                raise BackendError(f"radio.uri {where!r}: needs a port (mavlink+udp://HOST:PORT)")
            if host in ("", "0.0.0.0"):
                local: tuple[str, int] = ("0.0.0.0", port)
                self._remote = None
                self._listening = True
            else:
                local = ("0.0.0.0" if host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0)
                self._remote = (host, port)
            try:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _Udp(self), local_addr=local
                )
            except OSError as exc:
                raise BackendError(f"radio.uri {where!r}: cannot open UDP socket: {exc}") from exc
            self._transport = transport
        else:
            self._open_serial(where)
        if self.owns_protocol:  # else the Station polls its protocol
            self._task = loop.create_task(self._run(), name="mavlink-backend")
        timeout = self.settings.connect_timeout_s
        try:
            await asyncio.wait_for(self._heard.wait(), timeout)
        except TimeoutError:
            await self.close()
            raise BackendError(
                f"radio.uri {where!r}: no HEARTBEAT from a MAVLink vehicle within {timeout:g} s"
            ) from None
        log.info("MAVLink vehicle %s: connected, mode %s", where, self.proto.mode)

    def _open_serial(self, where: str) -> None:
        try:
            import serial  # pyserial, optional
        except ImportError as exc:
            raise BackendError(
                f"radio.uri {where!r}: mavlink+serial:// needs pyserial (pip install pyserial)"
            ) from exc
        query = parse_qs(self.uri.query)
        try:
            baud = int(query.get("baud", ["921600"])[0])
        except ValueError:
            raise BackendError(f"radio.uri {where!r}: baud must be an integer") from None
        try:
            self._serial = serial.Serial(self.uri.path, baud, timeout=0, write_timeout=0)
        except Exception as exc:
            raise BackendError(f"radio.uri {where!r}: cannot open {self.uri.path}: {exc}") from exc
        loop = asyncio.get_running_loop()

        def readable() -> None:
            try:
                data = self._serial.read(self._serial.in_waiting or 1)
            except Exception as exc:
                self.proto.tel.last_error = f"serial read: {exc}"
                return
            if data:
                self._on_bytes(data)

        loop.add_reader(self._serial.fileno(), readable)

    async def _run(self) -> None:
        while True:
            # The protocol says when it next needs to run (heartbeat, retries, link loss);
            # at most POLL_MAX_WAIT_S so a datagram that changed that is seen soon.
            wait = min(self.proto.next_deadline() - self._now(), POLL_MAX_WAIT_S)
            await asyncio.sleep(max(0.0, wait))
            now = self._now()
            self._send(self.proto.poll(now))
            connected = self.proto.tel.connected
            if self._was_connected and not connected:
                log.warning("MAVLink: %s", self.proto.tel.last_error)
            elif connected and not self._was_connected:
                log.info("MAVLink: link up (mode %s)", self.proto.mode)
            self._was_connected = connected
            self._changed.set()

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._serial is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._serial.fileno())
                self._serial.close()
            self._serial = None
        for futs in self._waiters.values():
            for fut in futs:
                if not fut.done():
                    fut.set_result(None)
        self._waiters.clear()

    # ------------------------------------------------------------------ commands

    def _on_command_result(self, command: int, result: int | None) -> None:
        for fut in self._waiters.pop(command, []):
            if not fut.done():
                fut.set_result(result)

    def _waiter(self, command: int) -> asyncio.Future[int | None]:
        fut: asyncio.Future[int | None] = asyncio.get_running_loop().create_future()
        self._waiters.setdefault(command, []).append(fut)
        return fut

    async def _await_command(self, command: int, fut: asyncio.Future[int | None]) -> None:
        try:
            result = await asyncio.wait_for(fut, ACK_WAIT_S)
        except TimeoutError:
            result = None
        name = mc.command_name(command)
        if result is None:
            raise BackendError(f"MAVLink {name}: no COMMAND_ACK from the vehicle")
        if result != M.MAV_RESULT_ACCEPTED:
            raise BackendError(f"MAVLink {name}: refused by the vehicle ({mc.result_name(result)})")

    async def configure(self) -> None:
        """Tell the vehicle's EKF2 the mocap noise (EKF2_EVP_NOISE, EKF2_EVA_NOISE)."""
        params = BACKENDS_BY_NAME["mavlink"].params(self.settings)
        self._send(self.proto.configure(params, self._now()))
        await self._await_params(params)

    async def _await_params(self, params: dict[str, float]) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + PARAM_WAIT_S
        while any(self.proto.waiting_for_param(n) for n in params):
            left = deadline - loop.time()
            if left <= 0:
                break
            self._changed.clear()
            await wait_event(self._changed, left)
        missing = [n for n, v in params.items() if abs(self.proto.params.get(n, v + 1) - v) > 1e-6]
        if missing:
            raise BackendError(f"MAVLink: the vehicle did not confirm parameter(s) {missing}")

    async def perform(self, action: RadioAction) -> None:
        """Send one action and wait for its COMMAND_ACK; BackendError on refusal or silence."""
        command = _ACTION_COMMANDS.get(action.kind)
        datagrams = self.proto.action(action, self._now())
        if command is None:
            self._send(datagrams)
            return
        fut = self._waiter(command)  # before sending: the ACK must find its waiter
        self._send(datagrams)
        await self._await_command(command, fut)

    def emergency_stop(self) -> None:
        self._send(self.proto.emergency_stop(self._now()))

    def transmit(self, data: bytes, lane: Lane) -> None:
        tag = None
        if self.trace is not None and lane in (Lane.SETPOINT, Lane.POSE):
            tag = self.trace.take(lane.value)
        self._send([data])
        if tag is not None:
            self._traced(lane.value, tag)

    def send_setpoint(self, setpoint: Setpoint) -> None:
        tag = None if self.trace is None else self.trace.take("setpoint")
        datagrams = self.proto.setpoint(setpoint, self._now())
        self._send(datagrams)
        if tag is not None and datagrams:
            self._traced("setpoint", tag)

    def send_pose(self, position: Vec, quaternion: Quat, timestamp_s: float) -> None:
        tag = None if self.trace is None else self.trace.take("pose")
        datagrams = self.proto.pose(position, quaternion, timestamp_s, self._now())
        self._send(datagrams)
        if tag is not None and datagrams:
            self._traced("pose", tag)

    def _traced(self, kind: str, tag: Tag) -> None:
        """Latency trace: stamped once the last datagram left (`sendto` returned)."""
        if self.trace is not None:
            self.trace.sent(kind, tag)

    def telemetry(self) -> Telemetry:
        self.proto.update_state(self._now())
        return self.proto.tel
