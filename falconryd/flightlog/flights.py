"""One log per flight: the daemon's flight-log writer that opens a new MCAP at each flight.

A flight begins with the state change out of a rest state into the air (an
accepted `start`: the state machine's `GROUND_STATES` → `AIRBORNE_STATES`)
and ends when it comes back to rest (on the ground, on the palm, e-stop,
halted); its log goes on `daemon.flight_tail_s` longer (the rest on the palm,
an e-stop's fall). It is one file,

    flight-20261217T130501Z-P07-t003.mcap     (UTC start, participant, trial)
    flight-20261217T130501Z.mcap              (outside a session)

Between flights the daemon records an idle log, `idle-<UTC>.mcap`: samples
decimated to `daemon.idle_log_hz` per channel, every event kept. A separate
file per idle span (and a new one every `daemon.idle_log_max_s`): files are
what retention deletes, and it never deletes the file being written, so one
rolling idle file would grow past any limit on a daemon left idle for days.

Every log starts with its `/run` record (config with the user's geometry,
versions, the session's tags) and, in a session, a `/session` record: each
file stands alone. `FlightBoundaries` is the sans-IO part (records and `now`
in, which log to switch to out); `FlightLogs` does the files. Closing a log
(its summary, a few ms of I/O) and retention (`flightlog.retention`) run on a
thread of their own, never on the event loop; a disk that fails while
rotating costs the log, never the flight.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from falconryd import events as ev
from falconryd.config import Config
from falconryd.errors import FalconrydError
from falconryd.flightlog import retention
from falconryd.flightlog.foxglove import FoxgloveTap
from falconryd.flightlog.recorder import Recorder
from falconryd.flightlog.records import RecordWriter
from falconryd.fsm.flight import AIRBORNE_STATES, GROUND_STATES, FlightState
from falconryd.ticker import Decimator

log = logging.getLogger("falconryd.flightlog")

# Never decimated in an idle log: what happened, not how things moved.
EVENT_CHANNELS = frozenset(
    {"/events", "/flight/state", "/gesture", "/safety/intervention", "/user", "/run",
     "/session", "/foxglove/log"}
)  # fmt: skip
# Idle logs flush a chunk this often (flights: the recorder's 0.5 s): at 2 Hz a 0.5 s chunk
# holds a handful of messages and compresses poorly; a crash loses at most this much idle.
IDLE_FLUSH_PERIOD_S = 5.0
RETIRE_TIMEOUT_S = 10.0  # at exit: how long to wait for the logs still being closed
REOPEN_PERIOD_S = 10.0  # without a log: how often to try opening one again


_STOP = object()  # the retire worker's end


class Kind(enum.Enum):
    FLIGHT = "flight"
    IDLE = "idle"


def _state(name: str) -> FlightState | None:
    try:
        return FlightState(name)
    except ValueError:
        return None


def takes_off(r: ev.Record) -> bool:
    """The record of a flight's beginning: out of a rest state into the air."""
    if not isinstance(r, ev.StateChanged):
        return False
    return _state(r.prev) in GROUND_STATES and _state(r.state) in AIRBORNE_STATES


def comes_to_rest(r: ev.Record) -> bool:
    """The record of a flight's end: from the air back to a rest state."""
    if not isinstance(r, ev.StateChanged):
        return False
    return _state(r.prev) in AIRBORNE_STATES and _state(r.state) in GROUND_STATES


class FlightBoundaries:
    """Where logs begin and end, from the Station's records (sans-IO).

    `step(records, now)` is called before `records` are written: it returns the kind of
    log to switch to first (a new flight, or idle after a flight's tail or a long idle
    span), or None to write them to the log open now.
    """

    def __init__(self, tail_s: float, idle_max_s: float, now: float) -> None:
        self.tail_s = float(tail_s)
        self.idle_max_s = float(idle_max_s)
        self.kind = Kind.IDLE
        self.opened_s = now
        self.ended_s: float | None = None  # when the flight came to rest

    def step(self, records: Iterable[ev.Record], now: float) -> Kind | None:
        records = list(records)
        if any(takes_off(r) for r in records):
            self.kind, self.opened_s, self.ended_s = Kind.FLIGHT, now, None
            return Kind.FLIGHT
        if self.kind is Kind.FLIGHT:
            if self.ended_s is None:
                if any(comes_to_rest(r) for r in records):
                    self.ended_s = now
                return None
            if now - self.ended_s < self.tail_s:
                return None
        elif now - self.opened_s < self.idle_max_s:
            return None
        self.kind, self.opened_s, self.ended_s = Kind.IDLE, now, None
        return Kind.IDLE


def log_name(kind: Kind, stamp: str, tags: Mapping[str, Any] | None = None) -> str:
    """`flight-<stamp>[-<participant>-t<trial>].mcap` or `idle-<stamp>.mcap`."""
    parts = [kind.value, stamp]
    if kind is Kind.FLIGHT and tags:
        if tags.get("participant"):
            parts.append(str(tags["participant"]))
        if tags.get("trial") is not None:
            parts.append(f"t{int(tags['trial']):03d}")
    return "-".join(parts) + ".mcap"


def _unique(path: Path) -> Path:
    """`path`, or `<stem>-2.mcap`, ... when a file of that name exists (the same second)."""
    if not path.exists():
        return path
    n = 2
    while (cand := path.with_name(f"{path.stem}-{n}{path.suffix}")).exists():
        n += 1
    return cand


class IdleWriter:
    """A recorder seen through a decimator: samples at most `rate_hz` per channel (and per
    rigid body on `/mocap/bodies`), every event channel whole."""

    def __init__(self, recorder: Recorder, rate_hz: float) -> None:
        self.recorder = recorder
        self.rate_hz = float(rate_hz)
        self._due: dict[Any, Decimator] = {}

    def declare(self, channel: str, schema: Mapping[str, Any]) -> None:
        self.recorder.declare(channel, schema)

    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None:
        if channel not in EVENT_CHANNELS:
            key = (channel, msg.get("body")) if channel == "/mocap/bodies" else channel
            dec = self._due.get(key)
            if dec is None:
                dec = self._due[key] = Decimator(self.rate_hz)
            if not dec.due(t):
                return
        self.recorder.write(channel, t, msg)

    def close(self) -> None:
        self.recorder.close()


class FlightLogs:
    """The daemon's flight-log writer: `write(records)` as `RecordWriter`, one file per flight.

    `run_msg(kind, stamp, tags)` makes each file's `/run` record; `next_trial()` is asked
    once per flight for its session tags (None outside a session); `config()` is the config
    flown now (the Foxglove scene's geometry: the user's r_p); `clock` is the daemon's.
    The Foxglove channels and the live view (`live`, kept across files) go through one
    `FoxgloveTap` whose recorder is swapped at each boundary.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        run_msg: Callable[[Kind, str, Mapping[str, Any] | None], Mapping[str, Any]],
        next_trial: Callable[[], Mapping[str, Any] | None] = lambda: None,
        config: Callable[[], Config] | None = None,
        clock: Callable[[], float],
        live: Iterable[Any] = (),
        epoch_offset_ns: int | None = None,
        background: bool = True,
    ) -> None:
        d = cfg.daemon
        self.directory = Path(d.flightlog_dir)
        self.limit_bytes = int(d.flightlog_max_gb * 1e9)
        self.idle_hz = d.idle_log_hz
        self.background = background
        self._run_msg = run_msg
        self._next_trial = next_trial
        self._config = config or (lambda: cfg)
        self._scene_cfg = cfg
        self.clock = clock
        now = clock()
        if epoch_offset_ns is None:  # one offset for every file: the daemon's loop clock
            epoch_offset_ns = time.time_ns() - time.monotonic_ns()
        self.epoch_offset_ns = int(epoch_offset_ns)
        self.tap = FoxgloveTap(None, cfg, live=live, epoch_offset_ns=self.epoch_offset_ns)
        self.boundaries = FlightBoundaries(d.flight_tail_s, d.idle_log_max_s, now)
        self.recorder: Recorder | None = None  # the file being written
        self.kind: Kind | None = None
        self.tags: Mapping[str, Any] | None = None  # the flight's session tags
        self.open_error: str | None = None  # why the last log could not be opened
        self._writer = RecordWriter(None)
        # Closing old files and retention: a worker thread, fed through a queue.
        self._retire_queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._retirer: threading.Thread | None = None
        self._closing: set[Path] = set()  # files a retiring thread still closes
        self._writing: Path | None = None  # the newest file opened (retention spares it)
        self._lock = threading.Lock()
        self._retry_s = now
        self.opened = 0  # files opened
        self.closed_logs = 0
        self._open(Kind.IDLE, now)  # and retention once, off the caller's thread

    # ------------------------------------------------------------------ the writer interface

    def write(self, records: Iterable[ev.Record]) -> None:
        """Record `records`, first switching files where a flight begins or ends."""
        records = records if isinstance(records, list) else list(records)
        now = self.clock()
        switch = self.boundaries.step(records, now)
        if switch is not None:
            self._open(switch, now)
        elif (
            self.recorder is None
            and self.boundaries.kind is Kind.IDLE  # a flight's is never reopened: its trial
            and now - self._retry_s >= REOPEN_PERIOD_S
        ):
            self._open(Kind.IDLE, now)  # the directory may be writable again
        self._writer.write(records)
        if self._writer.recorder is None and self.recorder is not None:
            # RecordWriter gave up on this file (a message it refused): say so in status.
            self.open_error = f"recording to {self.recorder.path} stopped"

    # ------------------------------------------------------------------ views

    @property
    def path(self) -> Path | None:
        return None if self.recorder is None else self.recorder.path

    @property
    def failure(self) -> str | None:
        """Why the log is not recording (None while it records)."""
        if self.recorder is None:
            return self.open_error
        return self.recorder.failure or (self.open_error if self._writer.recorder is None else None)

    @property
    def lost(self) -> int:
        return 0 if self.recorder is None else self.recorder.lost

    @property
    def closed(self) -> bool:
        return self.recorder is None or self.recorder.closed

    def status(self) -> dict[str, Any]:
        """The flight-log part of the daemon's `status`."""
        return {
            "flight_log": None if self.path is None else str(self.path),
            "flight_log_kind": None if self.kind is None else self.kind.value,
            "flight_log_error": self.failure,
            "flight_log_lost": self.lost,
            "flight_log_trial": None if self.tags is None else self.tags.get("trial"),
        }

    # ------------------------------------------------------------------ files

    def _open(self, kind: Kind, now: float) -> None:
        """Close the log open now (on a thread) and begin a `kind` log."""
        old, self.recorder = self.recorder, None
        self._writer = RecordWriter(None)
        self.tap.recorder = None
        self.kind = kind
        self.tags = self._next_trial() if kind is Kind.FLIGHT else None
        self._retry_s = now
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        rec: Recorder | None = None
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            path = _unique(self.directory / log_name(kind, stamp, self.tags))
            flush = IDLE_FLUSH_PERIOD_S if kind is Kind.IDLE else 0.5
            rec = Recorder(path, background=self.background, epoch_offset_ns=self.epoch_offset_ns,
                           flush_period_s=flush)  # fmt: skip
        except (FalconrydError, OSError) as exc:
            again = kind is Kind.IDLE and self.open_error == str(exc)  # a retry: said once
            self.open_error = str(exc)
            if again:
                pass
            elif kind is Kind.FLIGHT:
                log.error("flight log: %s; the flight goes on unrecorded", exc)
            else:
                log.error("flight log disabled: %s (daemon.flightlog_dir); 'start' is refused",
                          exc)  # fmt: skip
        self._spawn(old, rec)
        if rec is None:
            return
        self.open_error = None
        self.recorder = rec
        self.opened += 1
        self.tap.set_recorder(IdleWriter(rec, self.idle_hz) if kind is Kind.IDLE else rec)
        self._writer = RecordWriter(self.tap)
        cfg = self._config()
        if cfg is not self._scene_cfg:  # a user set since: the scene's circles follow
            self.tap.scene.set_config(cfg)
            self._scene_cfg = cfg
        try:
            # Straight to the file: through the tap, the scene would parse the /run config
            # again (tens of ms on the loop at every flight's start).
            self.tap.recorder.write("/run", now, self._run_msg(kind, stamp, self.tags))
            if self.tags is not None:
                self.tap.recorder.write("/session", now, dict(self.tags))
        except FalconrydError as exc:  # a closed or failed recorder: the flight flies on
            log.error("flight log %s: %s", rec.path, exc)
        what = "flight" if kind is Kind.FLIGHT else "idle"
        log.info("flight log: %s (%s)", rec.path, what)

    def _spawn(self, old: Recorder | None, new: Recorder | None) -> None:
        """Close `old` (if any), then apply retention, on a thread of their own (`new`, the
        file now written, is never deleted)."""
        with self._lock:
            if old is not None:
                self._closing.add(old.path)
            if new is not None:
                self._writing = new.path
        if self._retirer is None:  # one worker for the daemon's life: no thread start per file
            self._retirer = threading.Thread(target=self._retire_loop, name="flightlog-retire",
                                             daemon=True)  # fmt: skip
            self._retirer.start()
        self._retire_queue.put(old)

    def _retire_loop(self) -> None:
        while True:
            item = self._retire_queue.get()
            if item is _STOP:
                return
            try:
                self._retire(item)
            except Exception:  # never lose the worker: the next file must still be closed
                log.exception("flight log: closing or retention failed")

    def _retire(self, old: Recorder | None) -> None:
        if old is not None:
            try:
                old.close()
            except FalconrydError as exc:  # already said once by the recorder
                log.warning("flight log %s closed with an error: %s", old.path, exc)
            finally:
                with self._lock:
                    self._closing.discard(old.path)
                    self.closed_logs += 1
        with self._lock:
            protect = {*self._closing}
            if self._writing is not None:
                protect.add(self._writing)
        try:
            retention.enforce(self.directory, self.limit_bytes, protect)
        except OSError as exc:
            log.error("flight log retention failed: %s", exc)

    def close(self) -> None:
        """Close the log open now and wait (bounded) for the ones still being closed."""
        cur, self.recorder = self.recorder, None
        self.tap.recorder = None
        self._writer = RecordWriter(None)
        try:
            if cur is not None:
                cur.close()
        finally:
            for sink in self.tap.live:
                close = getattr(sink, "close", None)  # the live view's server
                if close is not None:
                    with contextlib.suppress(Exception):
                        close()
            if self._retirer is not None:
                self._retire_queue.put(_STOP)
                self._retirer.join(RETIRE_TIMEOUT_S)
                self._retirer = None
