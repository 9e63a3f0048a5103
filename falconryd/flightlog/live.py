"""The live view: the flight-log channels served over the Foxglove WebSocket protocol.

`LiveView` is a sink beside the recorder (`FoxgloveTap(recorder, cfg, live=[view])`):
the same channels, the same JSON, the same Unix-epoch times, to every Foxglove
viewer that connects (`ws://ADDRESS:PORT`, subprotocol `foxglove.websocket.v1`).
The server is foxglove-sdk's (the `live` extra), which runs on its own threads.
`write()` only puts the message on a bounded queue (a full one drops it,
counted in `dropped`); a thread of the view takes the queue every
`PERIOD_S`, encodes what some viewer subscribed to and hands it to the SDK.
Each viewer has a bounded queue there (`live.backlog`): one that reads too
slowly loses its oldest messages. Nothing on the loop ever waits for a viewer
(bench/live_view.py).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Mapping
from typing import Any

from falconryd.config import Config, LiveSettings
from falconryd.errors import FalconrydError
from falconryd.flightlog.foxglove import FoxgloveTap
from falconryd.flightlog.recorder import CHANNEL_SCHEMAS, encode

log = logging.getLogger(__name__)


CLOSE_TIMEOUT_S = 1.0
PERIOD_S = 0.02  # the sender thread wakes this often (batches: see Recorder's writer_period_s)
QUEUE_SIZE = 4096  # messages waiting for the sender thread (≈ 2 s of a flight's channels)


class LiveError(FalconrydError):
    """The live view cannot be served (foxglove-sdk missing, port taken)."""


def _sdk() -> Any:
    try:
        import foxglove
    except ImportError:
        raise LiveError("the live view needs foxglove-sdk: pip install 'falconryd[live]'") from None
    return foxglove


class LiveView:
    """A Foxglove WebSocket server fed like a recorder (`declare`, `write`, `close`)."""

    def __init__(
        self,
        settings: LiveSettings,
        *,
        epoch_offset_ns: int | None = None,
        name: str = "falconryd",
    ) -> None:
        """`epoch_offset_ns`: Unix time (ns) of t = 0 on the caller's clock (the recorder's;
        None: the monotonic clock's)."""
        fox = _sdk()
        self._fox = fox
        if epoch_offset_ns is None:
            epoch_offset_ns = time.time_ns() - time.monotonic_ns()
        self.epoch_offset_ns = int(epoch_offset_ns)
        self._context = fox.Context()
        try:
            self._server = fox.start_server(
                name=name,
                host=settings.address,
                port=settings.port,
                context=self._context,
                message_backlog_size=settings.backlog,
            )
        except Exception as exc:  # the SDK raises its own error types (bind failures)
            raise LiveError(
                f"live view: cannot listen on {settings.address}:{settings.port}: {exc}"
            ) from None
        self.address = settings.address
        self.port = int(self._server.port)
        self._declared: dict[str, dict] = {}
        self._channels: dict[str, Any] = {}  # the sender thread's
        self._queue: queue.SimpleQueue[tuple[str, float, Mapping[str, Any]] | None] = (
            queue.SimpleQueue()
        )
        self._open = True
        self.sent = 0  # messages handed to the SDK (some viewer subscribed)
        self.dropped = 0  # messages dropped on a full queue
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()
        log.info(
            "live view: ws://%s:%d (Foxglove: Open connection → Foxglove WebSocket)",
            self.address,
            self.port,
        )

    @property
    def url(self) -> str:
        return f"ws://{self.address}:{self.port}"

    def declare(self, channel: str, schema: Mapping[str, Any]) -> None:
        """Use `schema` (with a "title") for `channel`, as `Recorder.declare`."""
        self._declared[channel] = dict(schema)

    def _open_channel(self, channel: str) -> Any:
        schema = self._declared.get(channel) or CHANNEL_SCHEMAS.get(channel)
        ch = self._fox.Channel(
            channel,
            schema=schema,  # None: schemaless JSON
            message_encoding="json",
            context=self._context,
        )
        self._channels[channel] = ch
        return ch

    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None:
        """Queue `msg` for the viewers (never blocks; the message must not change after)."""
        if not self._open:
            return
        if self._queue.qsize() >= QUEUE_SIZE:
            self.dropped += 1
            return
        self._queue.put((channel, t, msg))

    def _run(self) -> None:
        """The sender thread: every PERIOD_S, encode and log what is queued."""
        q = self._queue
        while True:
            time.sleep(PERIOD_S)
            while True:
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    return
                channel, t, msg = item
                try:
                    self._send(channel, t, msg)
                except Exception as exc:  # a message the SDK refuses: that one only
                    log.warning("live view: %s not sent: %s", channel, exc)

    def _send(self, channel: str, t: float, msg: Mapping[str, Any]) -> None:
        ch = self._channels.get(channel)
        if ch is None:
            ch = self._open_channel(channel)  # advertised to viewers from now on
        if not ch.has_sinks():
            return  # nobody subscribed: not even encoded
        ch.log(encode(msg), log_time=round(t * 1e9) + self.epoch_offset_ns)
        self.sent += 1

    def close(self) -> None:
        """Stop the server (idempotent); waits at most CLOSE_TIMEOUT_S.

        The SDK's stop waits for every viewer's close handshake, which a stuck viewer
        never completes: it runs on a thread of its own, left to end with the process.
        """
        server, self._server = self._server, None
        if server is None:
            return
        self._open = False
        self._queue.put(None)
        self._thread.join(CLOSE_TIMEOUT_S)
        stopper = threading.Thread(target=server.stop, name="live-view-stop", daemon=True)
        stopper.start()
        stopper.join(CLOSE_TIMEOUT_S)
        if stopper.is_alive():
            log.warning(
                "live view: a viewer did not close within %.1f s; not waiting", CLOSE_TIMEOUT_S
            )

    def __repr__(self) -> str:
        return f"LiveView({self.url})"


def open_live_view(settings: LiveSettings, epoch_offset_ns: int | None) -> LiveView | None:
    """The live view when `live.enabled`, else None; a failure is one error line, not fatal."""
    if not settings.enabled:
        return None
    try:
        return LiveView(settings, epoch_offset_ns=epoch_offset_ns)
    except LiveError as exc:
        log.error("%s; flying without it", exc)
        return None


def tap(recorder: Any, cfg: Config) -> FoxgloveTap | None:
    """The daemon's flight-log writer: `recorder` (may be None) with the Foxglove channels,
    and the live view when `live.enabled`. None when there is neither."""
    offset = getattr(recorder, "epoch_offset_ns", None)
    view = open_live_view(cfg.live, offset)
    if recorder is None and view is None:
        return None
    return FoxgloveTap(recorder, cfg, live=[view] if view is not None else [])
