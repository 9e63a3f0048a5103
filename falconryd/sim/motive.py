"""A fake OptiTrack Motive: a NatNet server speaking the real protocol through the project's codec.

The sans-IO `MotiveServer` answers commands (`handle`) and builds frames
(`frame`); `serve_motive` puts it on UDP: a command socket (Motive's 1510)
and a data stream (1511) at 120 Hz (up to 360 Hz), multicast or unicast.

What it answers, as Motive does:

* CONNECT of any length (0–273 payload bytes, as clients send) and
  DISCOVERY → SERVERINFO (app "Motive", NatNet version, clock, data port,
  multicast flag and group);
* REQUEST_MODELDEF → MODELDEF with rigid bodies `flapper` 1, `hand` 2,
  `chest` 3 (the authors' lab);
* ECHOREQUEST → ECHORESPONSE; KEEPALIVE (a unicast client's heartbeat: frames
  then also go to the socket that sends it; otherwise unicast frames go to the
  client's address at the advertised data port);
  REQUEST_FRAMEOFDATA → the newest frame;
* REQUEST "Bitstream,M.m" → switch the bitstream version (3.0–4.2), reply 0
  (1 for a version it cannot stream); "FrameRate" → the rate as float32;
  "AnalogSamplesPerMocapFrame", the timeline commands and NatNetLib's
  "service…" handshake → 0; anything else →
  UNRECOGNIZED_REQUEST carrying a sender block (what Motive answered
  "TestRequest" in the real capture).

It is as lenient as Motive in what it accepts: REQUEST_MODELDEF,
REQUEST_FRAMEOFDATA, KEEPALIVE and DISCONNECT carry no content, but clients send
them with a payload of 0 or 1 byte, with or without a NUL — OptiTrack's Python
sample declares 0 bytes and sends a NUL anyway, the PyPI `natnet` client
declares and sends one NUL — and Motive answers them all. The project's codec
stays strict (it round-trips exact bytes); `lenient_request` is applied first.

Frames carry the world's samples in Motive's frame (Y-up by default, or Z-up),
tracking-valid cleared for occluded bodies, the frame time as timestamp and
camera clock ticks, and (4.1+) the precision timestamp.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import struct
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from falconryd.errors import FalconrydError
from falconryd.mocap import natnet
from falconryd.mocap.natnet import NatNetError
from falconryd.mocap.natnet.fast import encode_rigid_body_frame
from falconryd.scene import RigidBodySample

log = logging.getLogger(__name__)

Addr = tuple[str, int]
DEFAULT_BODIES: Mapping[str, int] = {"flapper": 1, "hand": 2, "chest": 3}
MAX_RATE_HZ = 360.0
UNICAST_CLIENT_TIMEOUT_S = 10.0  # a unicast client that stops sending keep-alives is dropped
# Requests without content, which clients send with a stray byte.
_CONTENTLESS = {
    natnet.MessageId.REQUEST_MODELDEF: natnet.RequestModelDef,
    natnet.MessageId.REQUEST_FRAMEOFDATA: natnet.RequestFrameOfData,
    natnet.MessageId.KEEPALIVE: natnet.KeepAlive,
    natnet.MessageId.DISCONNECT: natnet.Disconnect,
}
# Commands Motive acknowledges with 0 (NatNet SDK's documented Motive commands).
_ACKNOWLEDGED = {
    "analogsamplespermocapframe", "timelineplay", "timelinestop", "setplaybackcurrentframe",
    "startrecording", "stoprecording", "livemode", "editmode",
}  # fmt: skip


def lenient_request(datagram: bytes) -> natnet.Message | None:
    """A content-less request sent with 0 or 1 payload byte (NUL or not, declared or not).

    None when `datagram` is not one: it then goes to the strict codec.
    """
    if len(datagram) not in (4, 5):
        return None
    msg_id, declared = struct.unpack_from("<HH", datagram)
    cls = _CONTENTLESS.get(msg_id)  # type: ignore[call-overload]
    if cls is None or declared > 1:
        return None
    return cls()


class MotiveError(FalconrydError):
    """The fake Motive was given settings it cannot serve."""


@dataclass
class MotiveSettings:
    version: tuple[int, int] = (4, 1)
    up_axis: Literal["y", "z"] = "y"
    rate_hz: float = 120.0
    bodies: Mapping[str, int] = field(default_factory=lambda: dict(DEFAULT_BODIES))
    multicast: bool = True
    multicast_group: str = "239.255.42.99"
    # Local address to send multicast from; None: the default route's NIC (then the datagrams'
    # source is that NIC's address, not 127.0.0.1).
    multicast_interface: str | None = None
    command_port: int = 1510
    data_port: int = 1511
    clock_hz: int = 10_000_000  # HighResClockFrequency, ticks per second

    def __post_init__(self) -> None:
        natnet.check_version(tuple(self.version))  # type: ignore[arg-type]
        if not 0 < self.rate_hz <= MAX_RATE_HZ:
            raise MotiveError(f"motive rate_hz {self.rate_hz}: must be in (0, {MAX_RATE_HZ:g}]")
        if self.up_axis not in ("y", "z"):
            raise MotiveError(f"motive up_axis {self.up_axis!r}: 'y' or 'z'")


class MotiveServer:
    """Sans-IO NatNet server: `handle(datagram, addr, now)` → replies, `frame(samples, t)`."""

    def __init__(self, settings: MotiveSettings | None = None) -> None:
        self.settings = s = settings or MotiveSettings()
        self.version: tuple[int, int] = tuple(s.version)  # type: ignore[assignment]
        self.frame_number = 0
        self.last_frame: bytes | None = None
        self.clients: dict[Addr, float] = {}  # unicast: address → last heard (s)
        self.keepalive_addrs: dict[Addr, float] = {}  # unicast: sockets that send keep-alives
        self.counters: dict[str, int] = {"rx": 0, "rx_bad": 0, "frames": 0, "requests": 0}

    # --- commands -------------------------------------------------------------------------------

    def server_info(self) -> natnet.ServerInfo:
        s = self.settings
        return natnet.ServerInfo(
            app_name="Motive",
            app_version=(3, 1, 0, 0),
            natnet_version=(self.version[0], self.version[1], 0, 0),
            clock_frequency_hz=s.clock_hz,
            data_port=s.data_port,
            multicast=s.multicast,
            multicast_group=s.multicast_group,
        )

    def model_def(self) -> natnet.ModelDef:
        descs: list[Any] = []
        for name, ident in self.settings.bodies.items():
            descs.append(natnet.MarkerSetDescription(name, ()))
            descs.append(natnet.RigidBodyDescription(name, ident))
        return natnet.ModelDef(tuple(descs))

    def handle(self, datagram: bytes, addr: Addr, now: float) -> list[tuple[bytes, Addr]]:
        """Answer one command datagram; a malformed one is counted and dropped."""
        self.counters["rx"] += 1
        msg = lenient_request(datagram)
        if msg is None:
            try:
                msg = natnet.decode(datagram, self.version)
            except NatNetError as exc:
                self.counters["rx_bad"] += 1
                log.debug("motive: bad datagram from %s: %s", addr, exc)
                return []
        reply: natnet.Message | None = None
        if isinstance(msg, natnet.Connect | natnet.Discovery):
            self.clients[addr] = now
            reply = self.server_info()
        elif isinstance(msg, natnet.KeepAlive):
            self.clients[addr] = now
            self.keepalive_addrs[addr] = now
        elif isinstance(msg, natnet.Disconnect):
            self.clients.pop(addr, None)
            self.keepalive_addrs.pop(addr, None)
        elif isinstance(msg, natnet.RequestModelDef):
            reply = self.model_def()
        elif isinstance(msg, natnet.EchoRequest):
            ticks = int(now * self.settings.clock_hz)
            reply = natnet.EchoResponse(msg.timestamp, ticks)
        elif isinstance(msg, natnet.Request):
            self.counters["requests"] += 1
            reply = self._request(msg.command)
        elif isinstance(msg, natnet.RequestFrameOfData):
            return [(self.last_frame, addr)] if self.last_frame is not None else []
        else:  # a server-to-client message sent to the server
            reply = natnet.UnrecognizedRequest(b"")
        if reply is None:
            return []
        return [(natnet.encode(reply, self.version), addr)]

    def _request(self, command: str) -> natnet.Response | natnet.UnrecognizedRequest:
        name, _, arg = command.partition(",")
        name = name.strip().lower()
        if name == "bitstream":
            try:
                self.version = natnet.parse_version(arg)
            except NatNetError as exc:
                log.info("motive: %s", exc)
                return natnet.Response.of_int(1)
            return natnet.Response.of_int(0)
        if name == "framerate":
            return natnet.Response(struct.pack("<f", self.settings.rate_hz))
        if name in _ACKNOWLEDGED:
            return natnet.Response.of_int(0)
        if name.startswith("service"):
            # NatNetLib's private handshake ("service20,-1,<binary>"): Motive answers with a
            # RESPONSE of opaque bytes; any RESPONSE lets NatNetLib go on.
            return natnet.Response.of_int(0)
        log.debug("motive: unrecognized request %r", command)
        v = (self.version[0], self.version[1], 0, 0)
        return natnet.UnrecognizedRequest(natnet.Connect.make("Motive", (3, 1, 0, 0), v).payload)

    # --- frames ---------------------------------------------------------------------------------

    def frame(self, samples: Iterable[RigidBodySample], t: float) -> bytes:
        """One FRAMEOFDATA of world (Z-up) samples at frame time `t` (s), in Motive's frame."""
        rows = [
            (
                int(smp.body_id),
                tuple(np.asarray(smp.position, dtype=float).tolist()),
                tuple(np.asarray(smp.quaternion, dtype=float).tolist()),
                float(smp.mean_error_m),
                bool(smp.tracking_valid),
            )
            for smp in samples
        ]
        return self.frame_of_rows(rows, t)

    def frame_of_rows(self, rows: Iterable[tuple[Any, ...]], t: float) -> bytes:
        """`frame` of (id, (x, y, z), (qx, qy, qz, qw), mean error, valid) rows of floats
        (`World.mocap_rows`), packed in one precompiled struct (`natnet.fast`)."""
        yup = self.settings.up_axis == "y"
        flat: list[int | float] = []
        n = 0
        isfinite = math.isfinite
        for body_id, (px, py, pz), (qx, qy, qz, qw), err, tracked in rows:
            if yup:  # zup_to_yup_position / zup_to_yup_quat on floats (mocap rate × bodies)
                px, py, pz = px, pz, -py
                qx, qy, qz = qx, qz, -qy
            valid = tracked and isfinite(px) and isfinite(py) and isfinite(pz)
            if not valid:  # Motive sends zeros for a body it lost
                px = py = pz = qx = qy = qz = 0.0
                qw = 1.0
            flat += (body_id, px, py, pz, qx, qy, qz, qw, err, 0x01 if valid else 0x00)
            n += 1
        self.frame_number += 1
        ticks = int(t * self.settings.clock_hz)
        frac, whole = math.modf(max(t, 0.0))
        mid = max(ticks - self.settings.clock_hz // 500, 0)  # ~2 ms earlier
        data = encode_rigid_body_frame(
            self.version, self.frame_number, flat, n, (0, 0, t, mid, ticks, ticks),
            (int(whole), int(frac * 2**32) & 0xFFFFFFFF),
        )  # fmt: skip
        self.last_frame = data
        self.counters["frames"] += 1
        return data

    def data_destinations(self, now: float) -> list[Addr]:
        """Where frames go: the multicast group, or every unicast client heard recently."""
        s = self.settings
        if s.multicast:
            return [(s.multicast_group, s.data_port)]
        out: dict[Addr, None] = {}
        for table in (self.clients, self.keepalive_addrs):
            for addr, heard in list(table.items()):
                if now - heard > UNICAST_CLIENT_TIMEOUT_S:
                    del table[addr]
        # Frames go to each client's advertised data port, and to any socket that keeps the
        # session alive (a data socket). Never to a bare command socket: a client waiting
        # there for MODELDEF must not get a frame instead.
        for addr in self.clients:
            out[(addr[0], s.data_port)] = None
        for addr in self.keepalive_addrs:
            out[addr] = None
        return list(out)


# --- asyncio server ---------------------------------------------------------------------------

SampleSource = Callable[[float], Sequence[RigidBodySample]]


class _Cmd(asyncio.DatagramProtocol):
    def __init__(self, owner: MotiveService) -> None:
        self.owner = owner

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.owner.cmd_transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        o = self.owner
        for reply, to in o.core.handle(data, addr, o.clock()):
            o.cmd_transport.sendto(reply, to)


class MotiveService:
    """MotiveServer on UDP: commands on `command_port`, frames streamed at `rate_hz`.

    `source(t)` gives the bodies at frame time `t` (world Z-up, noise and
    occlusion applied); `drop(t)` → True drops that frame; `delay(t)` → seconds
    to hold it back (the scenario's network faults).
    """

    def __init__(
        self,
        core: MotiveServer,
        source: SampleSource,
        clock: Callable[[], float] = time.monotonic,
        drop: Callable[[float], bool] | None = None,
        delay: Callable[[float], float] | None = None,
        host: str = "127.0.0.1",
    ) -> None:
        self.core = core
        self.source = source
        self.clock = clock
        self.drop = drop
        self.delay = delay
        self.host = host
        self.cmd_transport: asyncio.DatagramTransport = None  # type: ignore[assignment]
        self.data_sock: socket.socket | None = None
        self._task: asyncio.Task[None] | None = None
        self._closed = False  # a frame held back by a mocap delay must not go out after close
        self.paused = False  # True: stream nothing (Motive stopped)

    @property
    def command_address(self) -> Addr:
        return self.cmd_transport.get_extra_info("sockname")[:2]

    async def start(self) -> MotiveService:
        s = self.core.settings
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(
            lambda: _Cmd(self), local_addr=(self.host, s.command_port)
        )
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        if s.multicast:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            if s.multicast_interface:
                # Send on that interface, from its address (receivers that filter on the
                # server address see it; they must join the group on that interface).
                iface = socket.inet_aton(s.multicast_interface)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, iface)
                self._bind_data_port(sock, s.multicast_interface)
            else:  # the kernel's default route picks the NIC, as for a client joining on 0.0.0.0
                self._bind_data_port(sock, "")
            self.data_sock = sock
        else:
            # Unicast frames leave from the command socket: one of the two ports SERVERINFO
            # announces, so a receiver can pin its source check to them (its own data
            # socket holds the data port when both run on one host).
            sock.close()
        self._task = asyncio.create_task(self._stream(), name="motive-stream")
        return self

    def _bind_data_port(self, sock: socket.socket, iface: str) -> None:
        """Multicast frames leave from the data port, as Motive's do (a capture of the real
        traffic shows it); where that port is taken without sharing, from any port."""
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((iface, self.core.settings.data_port))
        except OSError:
            sock.bind((iface, 0))

    def _send_frame(self, data: bytes) -> None:
        if self._closed:
            return
        for to in self.core.data_destinations(self.clock()):
            with contextlib.suppress(OSError):  # a vanished client must not stop the stream
                if self.data_sock is not None:
                    self.data_sock.sendto(data, to)
                elif self.cmd_transport is not None:  # unicast
                    self.cmd_transport.sendto(data, to)

    async def _stream(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / self.core.settings.rate_hz
        due = time.monotonic()
        while True:
            due += period
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            if time.monotonic() - due > period:  # overrun: skip missed frames, never bunch
                due = time.monotonic()
            if self.paused:
                continue
            t = self.clock()
            if self.drop is not None and self.drop(t):
                self.core.frame_number += 1  # lost on the network: a gap in the numbers
                continue
            data = self.core.frame(self.source(t), t)
            hold = self.delay(t) if self.delay is not None else 0.0
            if hold > 0:
                loop.call_later(hold, self._send_frame, data)
            else:
                self._send_frame(data)

    async def close(self) -> None:
        self._closed = True
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self.cmd_transport is not None:
            self.cmd_transport.close()
        if self.data_sock is not None:
            self.data_sock.close()
            self.data_sock = None


async def serve_motive(
    source: SampleSource,
    settings: MotiveSettings | None = None,
    *,
    host: str = "127.0.0.1",
    clock: Callable[[], float] = time.monotonic,
    drop: Callable[[float], bool] | None = None,
    delay: Callable[[float], float] | None = None,
) -> MotiveService:
    """Start a fake Motive streaming `source(t)`; `await service.close()` stops it."""
    return await MotiveService(MotiveServer(settings), source, clock, drop, delay, host).start()
