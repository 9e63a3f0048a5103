"""NatNet client: a sans-IO `NatNetClient` (handshake, frames) and its asyncio sockets.

    CONNECT ──▶ SERVERINFO (version, clock, multicast?) ──▶ REQUEST_MODELDEF ──▶ MODELDEF
    (names → ids; `ready` set) ──▶ frames … (silent for `silence_timeout_s`: start over)

* Only datagrams from `mocap.server_address` are accepted; the rest are
  counted (`foreign`) and dropped. Malformed datagrams are counted and
  dropped; warnings are rate-limited, never a log line per frame.
* Multicast: the data socket joins `multicast_group` on `local_interface`
  (lab PCs have several NICs). Unicast: KEEPALIVE every
  `keepalive_period_s`; frames arrive on the command socket.
* Newest wins: every datagram is decoded as it arrives (counters, rates);
  the newest frame waits for one consumer, so nothing queues without bound
  (older frames not yet consumed are counted as `superseded`).
* `NatNetClient` holds all the protocol logic, sans-IO; the Station owns one
  in both drivers. `MocapReceiver` wires one to its own sockets (tools, tests).
* A frame whose params say the tracked models changed triggers a new
  REQUEST_MODELDEF (at most once a second). A new SERVERINFO (a restarted
  Motive answering) re-runs the handshake.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from falconryd.config import MocapSettings
from falconryd.errors import FalconrydError
from falconryd.mocap import natnet
from falconryd.mocap.frames import frame_latency_s, to_mocap_frame
from falconryd.mocap.staleness import LateFilter
from falconryd.mocap.stream_guard import StreamGuard
from falconryd.scene import MocapFrame

log = logging.getLogger(__name__)

Addr = tuple[str, int]
RETRY_S = 1.0  # resend CONNECT / REQUEST_MODELDEF this often until answered
MODELDEF_MIN_INTERVAL_S = 1.0
WARN_PERIOD_S = 5.0
TIMER_MAX_WAIT_S = 0.05  # re-read the client's deadline at least this often
RECV_BUFFER = 4 * 1024 * 1024


class MocapError(FalconrydError):
    """The mocap receiver cannot be set up (bad address, socket refused)."""


class _RateLimited:
    """At most one warning per key per period; the suppressed count goes into the next."""

    def __init__(self, period: float = WARN_PERIOD_S) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, key: str, now: float, msg: str, *args: object) -> None:
        if now - self._last.get(key, -math.inf) < self.period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        log.warning(msg + (f" (+{n} similar suppressed)" if n else ""), *args)


RATE_WINDOW_S = 1.0  # a body's rate: tracked frames received over the last second


@dataclass
class _BodyStat:
    count: int = 0
    last_s: float = -math.inf
    # Receive times within RATE_WINDOW_S; the rate is (n − 1) / span. A mean of 1/Δt would
    # read far too high: bunched arrivals (Δt ≈ 0) dominate it.
    recent: deque[float] = field(default_factory=deque)

    def arrived(self, now: float) -> None:
        self.recent.append(now)
        while now - self.recent[0] > RATE_WINDOW_S:
            self.recent.popleft()

    @property
    def rate_hz(self) -> float:
        span = self.recent[-1] - self.recent[0] if len(self.recent) > 1 else 0.0
        return (len(self.recent) - 1) / span if span > 0 else 0.0


class NatNetClient:
    """Sans-IO NatNet client: the handshake, keep-alives, the silence watchdog, frame decoding.

    `start(now)` and `poll(now)` return the datagrams to send to Motive's
    command port; `receive(data, now)` takes one datagram from Motive and
    returns (datagrams to send, the frame to use or None). `next_deadline()`
    says when `poll` must next run. Frames are decoded by the one frame
    decoder, `natnet.FastFrameDecoder` (checked against `natnet.decode` in
    tests); other messages by `natnet.decode`.
    """

    def __init__(self, settings: MocapSettings) -> None:
        self.settings = settings
        self.body_ids: dict[str, int] = {}
        self.model_generation = 0  # bumped whenever body_ids changes
        self.server_info: natnet.ServerInfo | None = None
        self.version: natnet.Version | None = None
        self.model: natnet.ModelDef | None = None
        self.state = "idle"
        self._fixed_version = (
            None
            if settings.natnet_version == "auto"
            else natnet.parse_version(settings.natnet_version)
        )
        self._decoder: natnet.FastFrameDecoder | None = None
        self._last_frame_number: int | None = None
        self._number_before: int | None = None  # the last frame's number before a re-handshake
        self._late = LateFilter()  # frames that waited in the socket buffer (a stall)
        self._last_frame_s = -math.inf
        self._streaming_since = -math.inf
        self._last_modeldef_request = -math.inf
        self._last_send = -math.inf
        self._last_keepalive = -math.inf
        self._warn = _RateLimited()
        # Sequence and corruption checks (the source port is the transport's: it sees it).
        self.guard = StreamGuard()
        self._bodies: dict[int, _BodyStat] = {}
        self.latency_s: float | None = None
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "datagrams", "frames", "delivered", "superseded", "duplicates", "malformed",
                "late_dropped",
                "foreign", "early", "reconnects", "modeldef_requests", "server_infos",
            ),
            0,
        )  # fmt: skip

    @property
    def streaming(self) -> bool:
        return self.state == "streaming"

    # ------------------------------------------------------------------ timers

    def start(self, now: float) -> list[bytes]:
        """Begin (or begin again) the handshake: CONNECT now, resent until answered."""
        self._set_state("connecting")
        self.server_info = None
        self._last_send = -math.inf
        self._last_keepalive = -math.inf
        return self.poll(now)

    def next_deadline(self) -> float:
        """When `poll` must next run: a handshake retry, a keep-alive or the silence check."""
        s = self.settings
        t = math.inf
        if self.state in ("connecting", "describing"):
            t = self._last_send + RETRY_S
        elif self.state == "streaming":
            t = max(self._last_frame_s, self._streaming_since) + s.silence_timeout_s
        if not s.multicast and self.state != "idle":
            t = min(t, self._last_keepalive + s.keepalive_period_s)
        return t

    def poll(self, now: float) -> list[bytes]:
        """Handshake retries, keep-alives and the silence watchdog due by `now`."""
        s = self.settings
        out: list[bytes] = []
        if self.state == "streaming":
            last = max(self._last_frame_s, self._streaming_since)
            since = now - last
            # The deadline's own sum: `now - last >= timeout` can miss it by one ulp when `now`
            # is that deadline, and the timer would spin at it (lockstep: "did not advance").
            if now >= last + s.silence_timeout_s:
                self._warn.warn(
                    "silent", now, "mocap: no frame from %s for %.1f s; reconnecting",
                    s.server_address, since,
                )  # fmt: skip
                self.counters["reconnects"] += 1
                self._set_state("connecting")
                self._last_send = -math.inf
        if self.state == "connecting" and now - self._last_send >= RETRY_S:
            out.append(self._encode(natnet.Connect.make("falconryd", natnet_version=(4, 1, 0, 0))))
            self._last_send = now
        elif self.state == "describing" and now - self._last_send >= RETRY_S:
            out += self._request_modeldef(now, force=True)
            self._last_send = now
        if (
            not s.multicast
            and self.state != "idle"
            and now - self._last_keepalive >= (s.keepalive_period_s)
        ):
            out.append(self._encode(natnet.KeepAlive()))
            self._last_keepalive = now
        return out

    def stop(self) -> None:
        """The transport closed: back to idle (a new `start` begins again)."""
        self._set_state("idle")

    # ------------------------------------------------------------------ intake

    def receive(self, data: bytes, now: float) -> tuple[list[bytes], MocapFrame | None]:
        """One datagram from Motive: what to send back, and the frame to use (if it is one)."""
        self.counters["datagrams"] += 1
        if natnet.message_id(data) == natnet.MessageId.FRAMEOFDATA:
            return self._frame(data, now)
        try:
            msg = natnet.decode(data, self.version or (4, 1))
        except natnet.NatNetError as exc:
            self._malformed(now, exc)
            return [], None
        if isinstance(msg, natnet.ServerInfo):
            return self._server_info(msg, now), None
        if isinstance(msg, natnet.ModelDef):
            self._model_def(msg, now)
        elif isinstance(msg, natnet.Response | natnet.MessageString):
            log.debug("mocap: Motive says %r", msg)
        return [], None

    def fault(self, now: float) -> str | None:
        """The stream's named fault ("mocap stream corrupt: …"), if any."""
        return self.guard.fault(now)

    def _malformed(self, now: float, exc: Exception) -> None:
        self.counters["malformed"] += 1
        self.guard.malformed(now)
        self._warn.warn("malformed", now, "mocap: malformed datagram dropped: %s", exc)

    def _server_info(self, info: natnet.ServerInfo, now: float) -> list[bytes]:
        self.counters["server_infos"] += 1
        restarted = self.server_info is not None and self.state == "streaming"
        self.server_info = info
        server_version = (info.natnet_version[0], info.natnet_version[1])
        version = self._fixed_version or server_version
        try:
            natnet.check_version(version)
        except natnet.NatNetError:
            version = (4, 1)  # a newer server: ask for the newest bitstream we speak
        out: list[bytes] = []
        if version != server_version:
            out.append(self._encode(natnet.Request(f"Bitstream,{version[0]}.{version[1]}")))
        self.version = version
        self._decoder = natnet.FastFrameDecoder(version)
        if self._last_frame_number is not None:
            self._number_before = self._last_frame_number
        self._last_frame_number = None  # a (re)started Motive numbers its frames afresh
        self.guard.restart_numbering()
        # Its clock is not forgotten: a reconnect after frames stopped coming — all of them
        # too late, say — would learn their lateness as the link's own, and forward poses
        # that old as fresh. A restarted Motive's clock jumps back by its uptime, which the
        # filter follows by itself when that is long (`staleness.RESYNC_JUMP_S`); a restart
        # also numbers its frames from 1 again, which `_frame` takes for a new clock.
        if restarted:
            log.info("mocap: Motive announced itself again (restart?); re-reading models")
        if self.state in ("connecting", "streaming"):
            self._set_state("describing")
            self._last_send = now
            out += self._request_modeldef(now, force=True)
        return out

    def _model_def(self, model: natnet.ModelDef, now: float) -> None:
        self.model = model
        ids = model.rigid_bodies()
        if ids != self.body_ids:
            log.info("mocap: rigid bodies %s", ", ".join(f"{n}={i}" for n, i in ids.items()))
            self.model_generation += 1
        self.body_ids = ids
        if self.server_info is not None and self.state != "streaming":
            self._streaming_since = now
            self._set_state("streaming")

    def _frame(self, data: bytes, now: float) -> tuple[list[bytes], MocapFrame | None]:
        dec = self._decoder
        if dec is None:
            self.counters["early"] += 1  # before SERVERINFO told us the version
            return [], None
        try:
            fast = dec.decode(data)
        except natnet.NatNetError as exc:
            self._malformed(now, exc)
            return [], None
        if not self.guard.frame_ok(fast.frame_number, now):
            # a duplicate, reordered, or a wild number held until the next frame confirms it
            self.counters["duplicates"] = self.guard.counters["duplicates"]
            return [], None
        before, self._number_before = self._number_before, None
        if before is not None and fast.frame_number <= before:
            # The first frame after a re-handshake numbered at or below the last one before
            # it: a new Motive (the same one's late stream goes on counting up), a new clock.
            self._late = LateFilter()
        if self._late.late(fast.timestamp_s, now):
            self.counters["late_dropped"] += 1  # queued during a stall: never replayed
            return [], None
        self._last_frame_number = fast.frame_number
        self._last_frame_s = now
        self.counters["frames"] += 1
        if self.server_info is not None:
            self.latency_s = frame_latency_s(dec.stamps, self.server_info.clock_frequency_hz)
        frame = to_mocap_frame(fast, self.settings.up_axis, now, self.latency_s, self._late.wait_s)
        for b in frame.bodies:
            st = self._bodies.setdefault(b.body_id, _BodyStat())
            if b.tracking_valid:
                st.arrived(now)
                st.last_s = now
                st.count += 1
        out = self._request_modeldef(now) if fast.params & 0x02 else []  # models changed
        if self.state != "streaming":
            return out, None  # frames resume after a silence: wait for the handshake to finish
        self.counters["delivered"] += 1
        return out, frame

    def _request_modeldef(self, now: float, force: bool = False) -> list[bytes]:
        if force or now - self._last_modeldef_request >= MODELDEF_MIN_INTERVAL_S:
            self._last_modeldef_request = now
            self.counters["modeldef_requests"] += 1
            return [self._encode(natnet.RequestModelDef())]
        return []

    def _encode(self, msg: natnet.Message) -> bytes:
        return natnet.encode(msg, self.version or (4, 1))

    def _set_state(self, state: str) -> None:
        if state != self.state:
            log.info("mocap: %s → %s", self.state, state)
            self.state = state

    # ------------------------------------------------------------------ status

    def resolve(self, ref: int | str) -> int | None:
        """A body reference from config (NatNet id, or name from MODELDEF) → id, if known."""
        if isinstance(ref, int):
            return ref
        if ref.strip().lstrip("-").isdigit():
            return int(ref)
        return self.body_ids.get(ref)

    def stats(self, now: float) -> dict[str, Any]:
        """JSON-able view: state, server, counters, per-body rate and age, latency."""
        return {
            "state": self.state,
            "server": None
            if self.server_info is None
            else {
                "app": self.server_info.app_name,
                "app_version": ".".join(map(str, self.server_info.app_version)),
                "natnet": ".".join(map(str, self.server_info.natnet_version)),
                "multicast": self.server_info.multicast,
            },
            "version": None if self.version is None else f"{self.version[0]}.{self.version[1]}",
            "bodies": {
                str(i): {
                    "name": next((n for n, j in self.body_ids.items() if j == i), None),
                    "rate_hz": round(b.rate_hz, 2),
                    "age_s": round(now - b.last_s, 4) if math.isfinite(b.last_s) else None,
                }
                for i, b in sorted(self._bodies.items())
            },
            "frame_age_s": round(now - self._last_frame_s, 4)
            if math.isfinite(self._last_frame_s)
            else None,
            "latency_s": self.latency_s,
            "fault": self.guard.fault(now),
            "guard": dict(self.guard.counters),
            **self.counters,
        }


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, owner: MocapTransport) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self.owner._datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable (no Motive)
        self.owner.warn.warn("icmp", self.owner.clock(), "mocap: socket error: %s", exc)


Deliver = Callable[[bytes, float], None]


class MocapTransport:
    """The NatNet sockets: command socket (and multicast data socket).

    Datagrams from anyone but `mocap.server_address` are counted (`foreign`)
    and dropped; `deliver(data, now)` gets every other one at once, from the
    socket callback. Decoding a frame is cheap; what is not (the tracker) is
    the consumer's to coalesce: newest frame wins (`Station`, `MocapReceiver`).
    """

    def __init__(
        self,
        settings: MocapSettings,
        deliver: Deliver,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self.deliver = deliver
        self.clock = clock
        self.warn = _RateLimited()
        self.counters = {"foreign": 0, "foreign_port": 0, "send_errors": 0}
        # Frames only from Motive's port learned at SERVERINFO (the guard's source check).
        self.guard = StreamGuard()
        self._server_ip: str | None = None
        self._cmd: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self.opened = asyncio.Event()

    async def run(self, on_open: Callable[[float], None]) -> None:
        """Open the sockets (retrying on errors), call `on_open(now)`, deliver until cancelled."""
        while True:
            try:
                await self._open()
                on_open(self.clock())
                await asyncio.Event().wait()  # datagrams arrive through the callbacks
            except (OSError, MocapError) as exc:  # e.g. the NIC is not up yet at boot
                self.warn.warn("socket", self.clock(), "mocap: %s; retrying", exc)
                await asyncio.sleep(RETRY_S)
            finally:
                self.close()

    async def _open(self) -> None:
        s = self.settings
        loop = asyncio.get_running_loop()
        self._server_ip = _resolve_ipv4(s.server_address)
        cmd_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cmd_sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER)
        cmd_sock.bind((s.local_interface, 0))
        cmd_sock.setblocking(False)
        self._cmd, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), sock=cmd_sock)
        if s.multicast:
            self._data, _ = await loop.create_datagram_endpoint(
                lambda: _Proto(self), sock=multicast_socket(s)
            )
        self.opened.set()

    def close(self) -> None:
        for t in (self._cmd, self._data):
            if t is not None:
                t.close()
        self._cmd = self._data = None
        self.opened.clear()

    def send(self, datagrams: list[bytes]) -> None:
        """Datagrams to Motive's command port (dropped while the socket is closed)."""
        if self._cmd is None or self._server_ip is None:
            return
        for data in datagrams:
            try:
                self._cmd.sendto(data, (self._server_ip, self.settings.command_port))
            except OSError as exc:
                self.counters["send_errors"] += 1
                self.warn.warn("send", self.clock(), "mocap: send to Motive failed: %s", exc)

    def _datagram(self, data: bytes, addr: Addr) -> None:
        now = self.clock()
        if addr[0] != self._server_ip:
            self.counters["foreign"] += 1
            self.warn.warn(
                "foreign", now, "mocap: dropped datagram from %s (expecting Motive at %s)",
                addr[0], self._server_ip,
            )  # fmt: skip
            return
        mid = natnet.message_id(data)
        if mid == natnet.MessageId.SERVERINFO:
            s = self.settings
            self.guard.learn(addr[0], s.data_port, s.command_port)
        elif mid == natnet.MessageId.FRAMEOFDATA and not self.guard.source_ok(addr):
            self.counters["foreign_port"] += 1
            self.warn.warn(
                "port", now, "mocap: dropped a frame from %s:%d (Motive sends from %s)",
                addr[0], addr[1], self.guard.server,
            )  # fmt: skip
            return
        try:
            self.deliver(data, now)
        except Exception:  # a consumer bug must not stop mocap intake
            log.exception("mocap: handling a datagram failed")


class MocapReceiver:
    """A NatNet client on its own sockets feeding `on_frame(MocapFrame)` (tools and tests;
    the daemon's Station owns its `NatNetClient` and drives a `MocapTransport` itself)."""

    def __init__(
        self,
        settings: MocapSettings,
        on_frame: Callable[[MocapFrame], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.client = NatNetClient(settings)
        self.transport = MocapTransport(settings, self._deliver, clock)
        self.on_frame = on_frame
        self.clock = clock
        self.ready = asyncio.Event()
        self._latest: MocapFrame | None = None  # newest frame not yet handed on
        self._wake = asyncio.Event()

    @property
    def body_ids(self) -> dict[str, int]:
        return self.client.body_ids

    @property
    def state(self) -> str:
        return self.client.state

    @property
    def version(self) -> natnet.Version | None:
        return self.client.version

    @property
    def counters(self) -> dict[str, int]:
        return {**self.client.counters, **self.transport.counters}

    def stats(self, now: float) -> dict[str, Any]:
        return {**self.client.stats(now), **self.transport.counters}

    def resolve(self, ref: int | str) -> int | None:
        return self.client.resolve(ref)

    def fault(self, now: float) -> str | None:
        """The stream's named fault ("mocap stream corrupt: …"), if any."""
        return self.client.fault(now)

    async def run(self) -> None:
        """Run until cancelled: handshake, receive, reconnect on silence or socket errors."""
        tasks = [
            asyncio.create_task(self._timers(), name="mocap-timers"),
            asyncio.create_task(self._consume(), name="mocap-consume"),
        ]
        try:
            await self.transport.run(self._opened)
        finally:
            for t in tasks:
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            self.client.stop()
            self.ready.clear()

    def _opened(self, now: float) -> None:
        self.transport.send(self.client.start(now))

    async def _timers(self) -> None:
        while True:
            wait = self.client.next_deadline() - self.clock()
            await asyncio.sleep(min(max(0.0, wait), TIMER_MAX_WAIT_S))
            if self.transport.opened.is_set():
                self.transport.send(self.client.poll(self.clock()))
            self._update_ready()

    def _update_ready(self) -> None:
        if self.client.streaming:
            self.ready.set()
        else:
            self.ready.clear()

    def _datagram(self, data: bytes, addr: Addr, kind: str = "command") -> None:
        """As if `data` came from `addr` on a socket (tests)."""
        self.transport._datagram(data, addr)

    def _deliver(self, data: bytes, now: float) -> None:
        replies, frame = self.client.receive(data, now)
        self.transport.send(replies)
        self._update_ready()
        if frame is not None:
            if self._latest is not None:
                self.client.counters["superseded"] += 1
            self._latest = frame
            self._wake.set()

    async def _consume(self) -> None:
        """Newest frame wins: one consumer hands on the newest, nothing queues."""
        while True:
            await self._wake.wait()
            self._wake.clear()
            frame, self._latest = self._latest, None
            if frame is None:
                continue
            try:
                self.on_frame(frame)
            except Exception:  # a consumer bug must not stop mocap intake
                log.exception("mocap: on_frame failed")


def _resolve_ipv4(host: str) -> str:
    try:
        return socket.gethostbyname(host)
    except OSError as exc:
        raise MocapError(f"mocap.server_address {host!r} cannot be resolved: {exc}") from None


def multicast_socket(s: MocapSettings) -> socket.socket:
    """A UDP socket on `data_port` that joined `multicast_group` on `local_interface`."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        with contextlib.suppress(AttributeError, OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER)
        sock.bind(("", s.data_port))
        iface = "0.0.0.0" if s.local_interface in ("", "0.0.0.0") else s.local_interface
        mreq = struct.pack("4s4s", socket.inet_aton(s.multicast_group), socket.inet_aton(iface))
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        sock.setblocking(False)
    except OSError as exc:
        sock.close()
        raise MocapError(
            f"cannot join multicast {s.multicast_group}:{s.data_port} on {s.local_interface}: "
            f"{exc} (check mocap.local_interface, or set mocap.multicast: false)"
        ) from exc
    return sock
