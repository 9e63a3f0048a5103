"""Crazyflie backend on real cflib: `radio://0/80/2M/E7E7E7E7E7` (Crazyradio) or `udp://HOST:PORT`.

cflib owns the link (its driver, TOC download with a read-write cache,
parameter writes); every packet we stream is built by the sans-IO
`CrtpProtocol` (byte-identical to cflib's own senders) and handed to
`Crazyflie.send_packet` by one sender thread, so no cflib call ever runs on
the event loop. Packets heard from the vehicle come back from cflib's
thread to the loop with `call_soon_threadsafe` and feed the protocol's
telemetry; a silence longer than `radio.link_timeout_s` is a lost link
(cflib's 10 Hz latency ping guarantees traffic on a healthy link).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any
from urllib.parse import SplitResult

import cflib.crtp
from cflib.crazyflie import Crazyflie
from cflib.crtp.crtpstack import CRTPPacket

from falconryd.errors import BackendError
from falconryd.geometry import Quat, Vec
from falconryd.latency_trace import Tag
from falconryd.radio.base import Backend, Deliver, Lane, RadioProtocol
from falconryd.radio.crtp import (
    TELEMETRY_VARS,
    CrtpError,
    CrtpProtocol,
    crazyflie_params,
)
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, Telemetry

if TYPE_CHECKING:
    from falconryd.config import RadioSettings

log = logging.getLogger(__name__)

POLL_MAX_WAIT_S = 0.05  # re-read the protocol's deadline at least this often
# Reconnect: first retry after 0.5 s, doubling up to 5 s; silence this long also reconnects
# (a udp:// peer that went away without an error, a drone out of range).
RECONNECT_BACKOFF_S = (0.5, 5.0)
RECONNECT_SILENCE_S = 2.0
ARM_REPLY_TIMEOUT_S = 0.3
ARM_TRIES = 4
_drivers_ready = False
_drivers_lock = threading.Lock()


def _no_zero_thrust(*_args: object, **_kw: object) -> None:
    """Stands in for cflib's `Commander.send_setpoint` while a link closes (`_close_cf`)."""


def _settle(fut: asyncio.Future[Any], value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


def _init_drivers() -> None:
    global _drivers_ready
    with _drivers_lock:
        if not _drivers_ready:
            cflib.crtp.init_drivers()
            _drivers_ready = True


class _QuietUnknownBlocks(logging.Filter):
    """cflib's Log warns for every packet of a log block it did not create (ours)."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = record.getMessage()
        return "no LogEntry" not in msg and "No LogEntry" not in msg


logging.getLogger("cflib.crazyflie.log").addFilter(_QuietUnknownBlocks())


class _QuietFailedOpen(logging.Filter):
    """cflib logs a failed `open_link` with its whole traceback, then hands the same text to
    `connection_failed`, which we report as one line: drop the duplicate."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Couldn't load link driver")


logging.getLogger("cflib.crazyflie").addFilter(_QuietFailedOpen())


def failure_reason(msg: str) -> str:
    """cflib's `connection_failed` text (a message, often a traceback after it) → one phrase."""
    first = msg.strip().split("\n", 1)[0].strip()
    first = first.removeprefix("Couldn't load link driver: ").strip()
    if "Cannot find a Crazyradio Dongle" in first:
        return "no Crazyradio dongle found (is it plugged in, and may this user open it?)"
    return first or "the link failed"


class _Sender(threading.Thread):
    """The only thread that calls `Crazyflie.send_packet`: urgent first, then actions, then streams.

    Streams (setpoint, pose) keep only their newest packet: a slow link drops
    stale setpoints instead of queueing them. A stream packet may carry a
    latency-trace tag; `on_sent(name, tag)` runs right after it left.
    """

    def __init__(
        self, send: Callable[[bytes], None], on_sent: Callable[[str, Tag], None] | None = None
    ) -> None:
        super().__init__(name="falconryd-crtp-sender", daemon=True)
        self._send = send
        self._cond = threading.Condition()
        self._urgent: deque[bytes] = deque()
        self._fifo: deque[tuple[bytes, Callable[[], None] | None]] = deque()
        self._streams: dict[str, tuple[bytes, Tag | None]] = {}
        self._on_sent = on_sent
        self._closed = False
        self.sent = 0
        self.errors = 0

    def urgent(self, data: bytes) -> None:
        with self._cond:
            self._urgent.append(data)
            self._cond.notify()

    def queue(
        self, data: bytes, done: Callable[[], None] | None = None, supersede: str | None = None
    ) -> None:
        """In order after what is queued; `supersede` drops that stream's pending packet
        (it was computed before this one and must not follow it)."""
        with self._cond:
            if supersede is not None:
                self._streams.pop(supersede, None)
            self._fifo.append((data, done))
            self._cond.notify()

    def stream(self, name: str, data: bytes, tag: Tag | None = None) -> None:
        with self._cond:
            self._streams[name] = (data, tag)
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()

    def run(self) -> None:
        while True:
            done = None
            name, tag = "", None
            with self._cond:
                while not (self._urgent or self._fifo or self._streams or self._closed):
                    self._cond.wait()
                if self._urgent:
                    data = self._urgent.popleft()
                elif self._fifo:
                    data, done = self._fifo.popleft()
                elif self._streams:
                    name = next(iter(self._streams))
                    data, tag = self._streams.pop(name)
                else:
                    return
            try:
                self._send(data)
                self.sent += 1
                if tag is not None and self._on_sent is not None:
                    self._on_sent(name, tag)
            except Exception as exc:  # a driver error must not kill the sender
                self.errors += 1
                log.warning("crazyradio: send failed: %s", exc)
            if done is not None:
                done()


class CrazyradioBackend(Backend):
    """A Crazyflie (Flapper) through cflib. Use as `async with open_backend(uri, settings)`."""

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
        self.link_uri = uri.geturl()
        proto = protocol if protocol is not None else self.make_protocol(uri, settings)
        if not isinstance(proto, CrtpProtocol):
            raise BackendError(f"radio.uri {self.link_uri!r}: needs a CrtpProtocol")
        self.proto = proto
        self._cf: Any = None
        self._sender: _Sender | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._poll_task: asyncio.Task[None] | None = None
        self._reconnect_task: asyncio.Task[None] | None = None
        self._watch_task: asyncio.Task[None] | None = None
        self._closed = False

    @classmethod
    def make_protocol(cls, uri: SplitResult, settings: RadioSettings) -> CrtpProtocol:
        return CrtpProtocol.from_settings(settings)

    # --- lifetime -------------------------------------------------------------------------------

    async def connect(self) -> None:
        self._loop = asyncio.get_running_loop()
        await self._loop.run_in_executor(None, _init_drivers)
        self._cf = await self._open_link()
        self._sender = _Sender(self._send_now, self._traced)
        self._sender.start()
        self.proto.tel.connected = True
        self.proto.tel.state = "connected"
        if self.owns_protocol:  # else the Station polls its protocol
            self._poll_task = asyncio.create_task(self._poll_loop(), name="crazyradio-poll")
        self._watch_task = asyncio.create_task(self._watch_loop(), name="crazyradio-watch")

    async def _open_link(self) -> Any:
        """A new cflib Crazyflie with its link fully connected (TOCs); BackendError if not."""
        loop = asyncio.get_running_loop()
        timeout = self.settings.connect_timeout_s
        cf = Crazyflie(rw_cache=self._cache_dir())
        ready: asyncio.Future[None] = loop.create_future()

        def settle(exc: BaseException | None) -> None:
            if not ready.done():
                ready.set_exception(exc) if exc else ready.set_result(None)

        def on_failed(uri: str, msg: str) -> None:
            err = BackendError(
                f"radio.uri {self.link_uri!r}: no Crazyflie answered: {failure_reason(msg)}"
            )
            loop.call_soon_threadsafe(settle, err)

        cf.fully_connected.add_callback(lambda uri: loop.call_soon_threadsafe(settle, None))
        cf.connection_failed.add_callback(on_failed)
        cf.connection_lost.add_callback(
            lambda uri, msg: loop.call_soon_threadsafe(self._on_lost, cf, str(msg))
        )
        cf.packet_received.add_callback(self._on_packet_thread)
        # radio:// only (the udp driver reports none): cflib's 0–100 link quality
        cf.link_statistics.link_quality_updated.add_callback(
            lambda q: loop.call_soon_threadsafe(self._on_quality, float(q))
        )
        # open_link returns at once for udp://, but the TOC download behind it never
        # finishes on a silent peer: the timeout is ours.
        await loop.run_in_executor(None, cf.open_link, self.link_uri)
        try:
            await asyncio.wait_for(ready, timeout)
        except TimeoutError:
            await self._close_cf(cf)
            raise BackendError(
                f"radio.uri {self.link_uri!r}: no Crazyflie answered within {timeout:g} s "
                "(radio.connect_timeout_s); is it powered and on this channel/port?"
            ) from None
        except BackendError:
            await self._close_cf(cf)
            raise
        return cf

    async def _close_cf(self, cf: Any) -> None:
        # cflib's close_link first sends a zero-thrust setpoint: to a Crazyflie in the air that
        # stops the motors. We close links while it flies — a reconnect after 2 s of silence
        # (the link may be back by then), an exit after an on-board land in place — and its
        # own watchdog is the dead-man for a PC that is gone, so that packet never goes out.
        with contextlib.suppress(AttributeError):
            cf.commander.send_setpoint = _no_zero_thrust
        # A wedged driver must not hang shutdown: give cflib a few seconds, then walk away.
        loop = asyncio.get_running_loop()
        try:
            await asyncio.wait_for(loop.run_in_executor(None, cf.close_link), 3.0)
        except TimeoutError:
            log.warning("crazyradio: cflib close_link did not return within 3 s; abandoned")
        except Exception as exc:  # a driver already broken: nothing left to close
            log.debug("crazyradio: close_link: %s", exc)

    # --- reconnecting ---------------------------------------------------------------------------

    def _want_reconnect(self, why: str) -> None:
        if self._closed or (self._reconnect_task is not None and not self._reconnect_task.done()):
            return
        log.warning("crazyradio: link to %s lost (%s); reconnecting", self.link_uri, why)
        self._reconnect_task = asyncio.get_running_loop().create_task(
            self._reconnect(), name="crazyradio-reconnect"
        )

    async def _reconnect(self) -> None:
        """Reopen the link with backoff until it is back, then configure the vehicle again
        (a power-cycled drone has lost its parameters and our log block)."""
        tel = self.proto.tel
        delay = RECONNECT_BACKOFF_S[0]
        attempt = 0
        old, self._cf = self._cf, None  # nothing goes out on the dead link meanwhile
        # A new sender thread too: the old one can be wedged for good inside the dead link's
        # driver (cflib's udp driver reports a send error with the link's send lock held, and
        # its error handling can wait on a thread that waits on that lock) — then nothing we
        # queued would ever leave again, on the new link either. It is abandoned with the link.
        wedged, self._sender = self._sender, _Sender(self._send_now, self._traced)
        self._sender.start()
        if wedged is not None:
            wedged.stop()
        if old is not None:
            await self._close_cf(old)
        while not self._closed:
            attempt += 1
            tel.counters["reconnect_attempts"] = tel.counters.get("reconnect_attempts", 0) + 1
            tel.state = f"reconnecting (attempt {attempt})"
            try:
                self._cf = await self._open_link()
                await self.configure()
            except (BackendError, OSError) as exc:
                if self._cf is not None:
                    cf, self._cf = self._cf, None
                    await self._close_cf(cf)
                tel.last_error = f"reconnect attempt {attempt} failed: {exc}"
                log.info("crazyradio: %s; next try in %.1f s", tel.last_error, delay)
                await asyncio.sleep(delay)
                delay = min(delay * 2.0, RECONNECT_BACKOFF_S[1])
                continue
            tel.counters["reconnects"] = tel.counters.get("reconnects", 0) + 1
            tel.state = self.proto._state_word()
            tel.last_error = None
            log.warning("crazyradio: link to %s back after %d attempt(s)", self.link_uri, attempt)
            return

    def _cache_dir(self) -> str | None:
        path = os.path.expanduser(self.settings.toc_cache_dir or "")
        if not path:
            return None
        try:
            os.makedirs(path, exist_ok=True)
        except OSError as exc:
            log.warning("crazyradio: TOC cache %s unusable (%s); downloading TOCs", path, exc)
            return None
        return path

    async def configure(self) -> None:
        """Write the Flapper's parameters and wait until the vehicle confirms each one."""
        loop = asyncio.get_running_loop()
        cf = self._cf
        pending: dict[str, asyncio.Future[str]] = {}
        for p in crazyflie_params(self.settings.crazyflie):
            fut: asyncio.Future[str] = loop.create_future()
            pending[p.name] = fut
            group, name = p.name.split(".")

            def cb(full: str, value: str, fut: asyncio.Future[str] = fut) -> None:
                loop.call_soon_threadsafe(_settle, fut, value)

            cf.param.add_update_callback(group=group, name=name, cb=cb)
            try:
                await loop.run_in_executor(None, cf.param.set_value, p.name, p.value)
            except (KeyError, AttributeError) as exc:
                raise BackendError(f"Crazyflie parameter {p.name}: cannot set ({exc})") from exc
        try:
            await asyncio.wait_for(
                asyncio.gather(*pending.values()), self.settings.connect_timeout_s
            )
        except TimeoutError:
            missing = [n for n, f in pending.items() if not f.done()]
            raise BackendError(
                f"Crazyflie parameters not confirmed: {', '.join(missing)}"
            ) from None
        for p in crazyflie_params(self.settings.crazyflie):
            got = float(pending[p.name].result())
            if not math.isclose(got, float(p.value), rel_tol=1e-5, abs_tol=1e-6):
                raise BackendError(f"Crazyflie parameter {p.name}: wrote {p.value}, reads {got}")
        ids = {n: cf.log.toc.get_element_id(n) for n in TELEMETRY_VARS}
        if None in ids.values():
            log.warning("crazyradio: log TOC lacks some of %s: no telemetry block", TELEMETRY_VARS)
        else:
            for data in self.proto.start_telemetry(ids, self.clock(), period_ms=100):
                self._sender_or_fail().queue(data)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._poll_task is not None:
            self._poll_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._poll_task
        loop = asyncio.get_running_loop()
        if self._sender is not None:
            self._sender.stop()
            await loop.run_in_executor(None, self._sender.join, 2.0)
        for task in (self._watch_task, self._reconnect_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        if self._cf is not None:
            await self._close_cf(self._cf)
        self.proto.tel.connected = False
        self.proto.tel.state = "disconnected"

    # --- threads → loop -------------------------------------------------------------------------

    def _send_now(self, data: bytes) -> None:
        cf = self._cf
        if cf is not None and cf.link is not None:
            cf.send_packet(CRTPPacket(data[0], data[1:]))

    def _traced(self, name: str, tag: Tag) -> None:
        if self.trace is not None:
            self.trace.sent(name, tag)

    def _on_packet_thread(self, pk: Any) -> None:
        data = bytes((pk.header,)) + bytes(pk.data)
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # loop closing
                deliver = self.on_datagram or self.proto.receive
                loop.call_soon_threadsafe(deliver, data, self.clock())

    def _on_quality(self, percent: float) -> None:
        self.proto.tel.link_quality = max(0.0, min(1.0, percent / 100.0))

    def _on_lost(self, cf: Any, msg: str) -> None:
        if cf is not self._cf:
            return  # a link we already replaced
        tel = self.proto.tel
        tel.connected = False
        tel.state = "link lost"
        tel.last_error = f"link lost: {failure_reason(msg) if msg else 'driver error'}"
        self._want_reconnect(tel.last_error)

    async def _poll_loop(self) -> None:
        while True:
            # When the protocol next needs to run (a take-off setpoint, state request, link check).
            wait = min(self.proto.next_deadline() - self.clock(), POLL_MAX_WAIT_S)
            await asyncio.sleep(max(0.0, wait))
            for data in self.proto.poll(self.clock()):
                self.transmit(data, Lane.ORDERED)

    async def _watch_loop(self) -> None:
        """Silence over RECONNECT_SILENCE_S reconnects (cflib's udp:// reports no loss)."""
        while True:
            await asyncio.sleep(0.25)
            age = self.proto.tel.age(self.clock())
            if age > RECONNECT_SILENCE_S and self._cf is not None:
                self._want_reconnect(f"nothing heard for {age:.1f} s")

    def _sender_or_fail(self) -> _Sender:
        if self._sender is None or self._closed:
            raise BackendError(f"radio.uri {self.link_uri!r}: not connected")
        return self._sender

    # --- operations -----------------------------------------------------------------------------

    async def perform(self, action: RadioAction) -> None:
        sender = self._sender_or_fail()
        if action.kind is ActionKind.EMERGENCY_STOP:
            self.emergency_stop()
            return
        if not self.proto.check_link(self.clock()):
            raise BackendError(
                f"{action.kind.value}: the link to {self.link_uri} is down "
                f"({self.proto.tel.last_error or 'nothing heard'})"
            )
        try:
            packets = self.proto.action(action, self.clock())
        except CrtpError as exc:
            raise BackendError(f"{action.kind.value}: {exc}") from exc
        loop = asyncio.get_running_loop()
        sent: asyncio.Future[None] = loop.create_future()
        for i, data in enumerate(packets):
            last = i == len(packets) - 1

            def done(sent: asyncio.Future[None] = sent) -> None:
                loop.call_soon_threadsafe(_settle, sent, None)

            sender.queue(data, done if last else None)
        await asyncio.wait_for(sent, 2.0)
        if action.kind in (ActionKind.ARM, ActionKind.DISARM):
            await self._await_arm_reply(action, packets, sender)

    async def _await_arm_reply(
        self, action: RadioAction, packets: list[bytes], sender: _Sender
    ) -> None:
        """The supervisor answers arm/disarm: a refusal or silence is the action's failure."""
        want = action.kind is ActionKind.ARM
        for _attempt in range(ARM_TRIES):
            asked = self.clock()
            end = asked + ARM_REPLY_TIMEOUT_S
            while self.clock() < end:
                reply = self.proto.arm_reply
                if reply is not None and reply[0] >= asked:
                    _, ok, armed = reply
                    if ok and armed is want:
                        return
                    raise BackendError(
                        f"{action.kind.value}: refused by the drone's supervisor"
                        + (" (the drone is locked: power-cycle it)"
                           if self.proto.tel.state in ("locked", "crashed") else "")
                    )  # fmt: skip
                await asyncio.sleep(0.01)
            for data in packets:  # lost on the way (or its answer was): ask again
                sender.queue(data)
        raise BackendError(
            f"{action.kind.value}: the drone did not answer ({ARM_TRIES} tries, "
            f"{ARM_REPLY_TIMEOUT_S:g} s each)"
        )

    def emergency_stop(self) -> None:
        # Ahead of everything queued, and even when the link looks down: it costs nothing.
        if self._sender is not None:
            for data in self.proto.emergency_stop(self.clock()):
                self._sender.urgent(data)

    def transmit(self, data: bytes, lane: Lane) -> None:
        sender = self._sender
        if sender is None or self._closed:
            return  # not connected (yet, or any more): dropped, as on a lost link
        if lane is Lane.URGENT:
            sender.urgent(data)  # the emergency stop goes ahead of everything
        elif lane is Lane.ACTION:
            sender.queue(data, supersede="setpoint")
        elif lane is Lane.ORDERED:
            sender.queue(data)
        else:
            tag = None if self.trace is None else self.trace.take(lane.value)
            sender.stream(lane.value, data, tag)

    def send_setpoint(self, setpoint: Setpoint) -> None:
        sender = self._sender_or_fail()
        tag = None if self.trace is None else self.trace.take("setpoint")
        try:
            packets = self.proto.setpoint(setpoint, self.clock())
        except CrtpError as exc:
            raise BackendError(f"setpoint not sent: {exc}") from exc
        for data in packets:
            sender.stream("setpoint", data, tag)

    def send_pose(self, position: Vec, quaternion: Quat, timestamp_s: float) -> None:
        sender = self._sender_or_fail()
        tag = None if self.trace is None else self.trace.take("pose")
        try:
            packets = self.proto.pose(position, quaternion, timestamp_s, self.clock())
        except CrtpError as exc:
            raise BackendError(f"pose not forwarded: {exc}") from exc
        for data in packets:
            sender.stream("pose", data, tag)

    def telemetry(self) -> Telemetry:
        return self.proto.tel
