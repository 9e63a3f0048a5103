"""Asyncio NatNet client: handshake, multicast or unicast intake, newest frame wins.

    CONNECT ──▶ SERVERINFO (version, clock, multicast?) ──▶ REQUEST_MODELDEF ──▶ MODELDEF
    (names → ids; `ready` set) ──▶ frames … (silent for `silence_timeout_s`: start over)

* Only datagrams from `mocap.server_address` are accepted; the rest are
  counted (`foreign`) and dropped. Malformed datagrams are counted and
  dropped; warnings are rate-limited, never a log line per frame.
* Multicast: the data socket joins `multicast_group` on `local_interface`
  (lab PCs have several NICs). Unicast: KEEPALIVE every
  `keepalive_period_s`; frames arrive on the command socket.
* Newest wins: the socket callback only decodes and keeps the newest frame;
  one consumer hands it to `on_frame`, so nothing queues without bound
  (older frames not yet consumed are counted as `superseded`).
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
from collections.abc import Callable
from dataclasses import dataclass

from falconryd.config import MocapSettings
from falconryd.errors import FalconrydError
from falconryd.mocap import natnet
from falconryd.mocap.frames import frame_latency_s, to_mocap_frame
from falconryd.mocap.staleness import LateFilter
from falconryd.scene import MocapFrame

log = logging.getLogger(__name__)

Addr = tuple[str, int]
RETRY_S = 1.0  # resend CONNECT / REQUEST_MODELDEF this often until answered
MODELDEF_MIN_INTERVAL_S = 1.0
WARN_PERIOD_S = 5.0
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


@dataclass
class _BodyStat:
    count: int = 0
    last_s: float = -math.inf
    rate_hz: float = 0.0


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, owner: MocapReceiver, kind: str) -> None:
        self.owner = owner
        self.kind = kind

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self.owner._datagram(data, addr, self.kind)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable (no Motive)
        self.owner._warn.warn("icmp", self.owner.clock(), "mocap: socket error: %s", exc)


class MocapReceiver:
    """NatNet client feeding `on_frame(MocapFrame)` with the newest frame."""

    def __init__(
        self,
        settings: MocapSettings,
        on_frame: Callable[[MocapFrame], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self.on_frame = on_frame
        self.clock = clock
        self.ready = asyncio.Event()
        self.body_ids: dict[str, int] = {}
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
        self._server_ip: str | None = None
        self._cmd: asyncio.DatagramTransport | None = None
        self._data: asyncio.DatagramTransport | None = None
        self._latest: MocapFrame | None = None
        self._wake = asyncio.Event()
        self._last_frame_number: int | None = None
        self._late = LateFilter()  # frames that waited in the socket buffer (a stall)
        self._last_frame_s = -math.inf
        self._streaming_since = -math.inf
        self._last_modeldef_request = -math.inf
        self._warn = _RateLimited()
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

    # ------------------------------------------------------------------ public

    def resolve(self, ref: int | str) -> int | None:
        """A body reference from config (NatNet id, or name from MODELDEF) → id, if known."""
        if isinstance(ref, int):
            return ref
        if isinstance(ref, str) and ref.strip().lstrip("-").isdigit():
            return int(ref)
        return self.body_ids.get(ref)

    async def run(self) -> None:
        """Run until cancelled: handshake, receive, reconnect on silence or socket errors."""
        while True:
            try:
                await self._session()
            except (OSError, MocapError) as exc:  # e.g. the NIC is not up yet at boot
                self._warn.warn("socket", self.clock(), "mocap: %s; retrying", exc)
                await asyncio.sleep(RETRY_S)
            finally:
                self._close()

    def stats(self, now: float) -> dict:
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
            **self.counters,
        }

    # ------------------------------------------------------------------ session

    async def _session(self) -> None:
        s = self.settings
        loop = asyncio.get_running_loop()
        self._server_ip = _resolve_ipv4(s.server_address)
        cmd_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        cmd_sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECV_BUFFER)
        cmd_sock.bind((s.local_interface, 0))
        cmd_sock.setblocking(False)
        self._cmd, _ = await loop.create_datagram_endpoint(
            lambda: _Proto(self, "command"), sock=cmd_sock
        )
        if s.multicast:
            self._data, _ = await loop.create_datagram_endpoint(
                lambda: _Proto(self, "data"), sock=multicast_socket(s)
            )
        self._set_state("connecting")
        self.server_info = None
        consumer = asyncio.create_task(self._consume(), name="mocap-consume")
        try:
            await self._maintain()
        finally:
            consumer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await consumer

    async def _maintain(self) -> None:
        """Handshake retries, keep-alives and the silence watchdog, on absolute due times."""
        s = self.settings
        last_send = -math.inf
        last_keepalive = -math.inf
        while True:
            now = self.clock()
            if self.state == "connecting" and now - last_send >= RETRY_S:
                self._send(natnet.Connect.make("falconryd", natnet_version=(4, 1, 0, 0)))
                last_send = now
            elif self.state == "describing" and now - last_send >= RETRY_S:
                self._request_modeldef(now, force=True)
                last_send = now
            elif self.state == "streaming":
                since = now - max(self._last_frame_s, self._streaming_since)
                if since > s.silence_timeout_s:
                    self._warn.warn(
                        "silent", now, "mocap: no frame from %s for %.1f s; reconnecting",
                        s.server_address, since,
                    )  # fmt: skip
                    self.counters["reconnects"] += 1
                    self.ready.clear()
                    self._set_state("connecting")
                    last_send = -math.inf
                    continue
            if not s.multicast and now - last_keepalive >= s.keepalive_period_s:
                self._send(natnet.KeepAlive())
                last_keepalive = now
            await asyncio.sleep(min(0.05, s.silence_timeout_s / 4))

    async def _consume(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            frame, self._latest = self._latest, None
            if frame is None:
                continue
            self.counters["delivered"] += 1
            try:
                self.on_frame(frame)
            except Exception:  # a consumer bug must not stop mocap intake
                log.exception("mocap: on_frame failed")

    def _close(self) -> None:
        for t in (self._cmd, self._data):
            if t is not None:
                t.close()
        self._cmd = self._data = None
        self.ready.clear()
        self._set_state("idle")

    def _set_state(self, state: str) -> None:
        if state != self.state:
            log.info("mocap: %s → %s", self.state, state)
            self.state = state

    def _send(self, msg: natnet.Message) -> None:
        if self._cmd is None:
            return
        data = natnet.encode(msg, self.version or (4, 1))
        try:
            self._cmd.sendto(data, (self._server_ip, self.settings.command_port))
        except OSError as exc:
            self._warn.warn("send", self.clock(), "mocap: send to Motive failed: %s", exc)

    def _request_modeldef(self, now: float, force: bool = False) -> None:
        if force or now - self._last_modeldef_request >= MODELDEF_MIN_INTERVAL_S:
            self._last_modeldef_request = now
            self.counters["modeldef_requests"] += 1
            self._send(natnet.RequestModelDef())

    # ------------------------------------------------------------------ intake

    def _datagram(self, data: bytes, addr: Addr, kind: str) -> None:
        now = self.clock()
        self.counters["datagrams"] += 1
        if addr[0] != self._server_ip:
            self.counters["foreign"] += 1
            self._warn.warn(
                "foreign", now, "mocap: dropped datagram from %s (expecting Motive at %s)",
                addr[0], self._server_ip,
            )  # fmt: skip
            return
        if natnet.message_id(data) == natnet.MessageId.FRAMEOFDATA:
            self._frame(data, now)
            return
        try:
            msg = natnet.decode(data, self.version or (4, 1))
        except natnet.NatNetError as exc:
            self._malformed(now, exc)
            return
        if isinstance(msg, natnet.ServerInfo):
            self._server_info(msg, now)
        elif isinstance(msg, natnet.ModelDef):
            self._model_def(msg)
        elif isinstance(msg, natnet.Response | natnet.MessageString):
            log.debug("mocap: Motive says %r", msg)

    def _malformed(self, now: float, exc: Exception) -> None:
        self.counters["malformed"] += 1
        self._warn.warn("malformed", now, "mocap: malformed datagram dropped: %s", exc)

    def _server_info(self, info: natnet.ServerInfo, now: float) -> None:
        self.counters["server_infos"] += 1
        restarted = self.server_info is not None and self.state == "streaming"
        self.server_info = info
        server_version = (info.natnet_version[0], info.natnet_version[1])
        version = self._fixed_version or server_version
        try:
            natnet.check_version(version)
        except natnet.NatNetError:
            version = (4, 1)  # a newer server: ask for the newest bitstream we speak
        if version != server_version:
            self._send(natnet.Request(f"Bitstream,{version[0]}.{version[1]}"))
        self.version = version
        self._decoder = natnet.FastFrameDecoder(version)
        self._last_frame_number = None  # a (re)started Motive numbers its frames afresh
        self._late = LateFilter()  # and restarts its clock
        if restarted:
            log.info("mocap: Motive announced itself again (restart?); re-reading models")
        if self.state in ("connecting", "streaming"):
            self._set_state("describing")
            self._request_modeldef(now, force=True)

    def _model_def(self, model: natnet.ModelDef) -> None:
        self.model = model
        ids = model.rigid_bodies()
        if ids != self.body_ids:
            log.info("mocap: rigid bodies %s", ", ".join(f"{n}={i}" for n, i in ids.items()))
        self.body_ids = ids
        if self.server_info is not None and self.state != "streaming":
            self._streaming_since = self.clock()
            self._set_state("streaming")
            self.ready.set()

    def _frame(self, data: bytes, now: float) -> None:
        dec = self._decoder
        if dec is None:
            self.counters["early"] += 1  # before SERVERINFO told us the version
            return
        try:
            fast = dec.decode(data)
        except natnet.NatNetError as exc:
            self._malformed(now, exc)
            return
        last = self._last_frame_number
        if last is not None and fast.frame_number <= last and last - fast.frame_number < 60:
            self.counters["duplicates"] += 1  # unicast copies, UDP reordering
            return
        if self._late.late(fast.timestamp_s, now):
            self.counters["late_dropped"] += 1  # queued during a stall: never replayed
            return
        self._last_frame_number = fast.frame_number
        self._last_frame_s = now
        self.counters["frames"] += 1
        if self.server_info is not None:
            self.latency_s = frame_latency_s(dec.stamps, self.server_info.clock_frequency_hz)
        frame = to_mocap_frame(fast, self.settings.up_axis, now, self.latency_s)
        for b in frame.bodies:
            st = self._bodies.setdefault(b.body_id, _BodyStat())
            if b.tracking_valid:
                if math.isfinite(st.last_s) and now > st.last_s:
                    inst = 1.0 / (now - st.last_s)
                    st.rate_hz = inst if st.rate_hz == 0 else 0.95 * st.rate_hz + 0.05 * inst
                st.last_s = now
                st.count += 1
        if fast.params & 0x02:  # tracked models changed in Motive
            self._request_modeldef(now)
        if self.state == "connecting":
            return  # frames resume after a silence: wait for the handshake to finish
        if self._latest is not None:
            self.counters["superseded"] += 1
        self._latest = frame
        self._wake.set()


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
