"""Flight recorder: every run writes one MCAP file of JSON messages.

Each channel (topic) gets its own JSON schema, so the file opens in
Foxglove with typed fields. Callers give the loop (or simulated) time in
seconds; the MCAP log and publish times are that time plus an epoch offset
captured once (`epoch_offset_ns`, kept in the `falconryd.clock` metadata), so
viewers show the real date and `reader.load_log` gives the loop time back.

Crash safety: the writer closes the chunk in progress and flushes the file
every `flush_period_s` of log time (and whenever a chunk fills), so a
process that dies loses at most that much. Each flush writes the new chunk
*and* a closing tail (DataEnd, a Footer without summary, the magic) in one
`pwrite` over the previous tail (`_TailedFile`), so the file on disk is always
a complete MCAP that the standard `mcap` reader (`make_reader`) opens — after
SIGKILL too, up to the last flushed chunk. `reader.load_log` reads it (and an
older torn file) and says `truncated` when the real summary is missing;
`falconryd log recover` rewrites a torn file as a finished one.

A failing disk (ENOSPC, EFBIG, EIO) never stops a flight: the recorder puts
back the tail of the last good flush (so the file still opens), says why in
`failure` and one journal line, and later writes are counted in `lost`.

Background mode (`background=True`, the daemon's): `write()` only checks and
encodes the message and puts it on a bounded queue; a writer thread owns the
MCAP writer, the chunking, the compression and the file, so the periodic
chunk flush (about a millisecond of zstd and I/O) never runs on the event
loop. A full queue drops the message (counted in `dropped`, with a
rate-limited warning) instead of stalling the caller.
"""

from __future__ import annotations

import contextlib
import enum
import json
import logging
import math
import os
import queue
import struct
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import DataEnd, Footer, MessageIndex
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from falconryd import __version__
from falconryd.errors import FalconrydError
from falconryd.flightlog.reader import CLOCK_METADATA, ChannelData, FlightLog

log = logging.getLogger(__name__)


class RecorderError(FalconrydError):
    """The flight log cannot be written (bad path, closed recorder, bad message)."""


def _closing_tail() -> bytes:
    """DataEnd + a Footer without summary + the magic: what makes a data section a whole MCAP
    (readers then scan it linearly, as they do any file without a summary)."""
    rb = RecordBuilder()
    DataEnd(0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return bytes(rb.end()) + MCAP0_MAGIC


CLOSING_TAIL = _closing_tail()


# A Message record's head: opcode, record length, channel id, sequence, log and publish time.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 22  # the head after opcode and length: 2 + 4 + 8 + 8 bytes
_MESSAGE_OP = int(Opcode.MESSAGE)


class _ChunkAppender:
    """`Writer.add_message` of a chunking mcap Writer in one struct pack: the same bytes, the
    same chunk and summary indexes and statistics, without the library's dozen Python calls a
    message (a Message record, a write per field, a seek back for the length).

    It keeps the Writer's own state, which mcap holds in name-mangled attributes; `of(writer)`
    is None when this mcap version lays them out otherwise, and the public call is used.
    `tests/test_recorder.py` writes a log both ways and compares the files byte
    for byte.
    """

    def __init__(self, stats: Any, chunks: Any, chunk_size: int, finalize: Any) -> None:
        self._stats = stats
        self._chunks = chunks
        self._chunk_size = chunk_size
        self._finalize = finalize

    @classmethod
    def of(cls, writer: Writer) -> _ChunkAppender | None:
        stats = getattr(writer, "_Writer__statistics", None)
        chunks = getattr(writer, "_Writer__chunk_builder", None)
        chunk_size = getattr(writer, "_Writer__chunk_size", None)
        finalize = getattr(writer, "_Writer__finalize_chunk", None)
        fields = ("message_count", "message_start_time", "message_end_time")
        if (
            stats is None
            or chunks is None
            or not isinstance(chunk_size, int)
            or finalize is None
            or not all(hasattr(stats, f) for f in (*fields, "channel_message_counts"))
            or not all(
                hasattr(chunks, f) for f in ("num_messages", "message_indices", "record_writer")
            )
            or not hasattr(chunks.record_writer, "_buffer")
        ):
            return None
        return cls(stats, chunks, chunk_size, finalize)

    def add(self, channel_id: int, ns: int, data: bytes, seq: int) -> None:
        """`writer.add_message(channel_id, ns, data, ns, seq)`, line for line."""
        st = self._stats  # min/max of ints as comparisons: the same values
        if st.message_count == 0 or ns < st.message_start_time:
            st.message_start_time = ns
        if ns > st.message_end_time:
            st.message_end_time = ns
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._chunks
        if cb.num_messages == 0 or ns < cb.message_start_time:
            cb.message_start_time = ns
        if ns > cb.message_end_time:
            cb.message_end_time = ns
        index = cb.message_indices.get(channel_id)
        if not index:
            index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        buf = cb.record_writer._buffer  # a new BytesIO after each chunk
        index.records.append((ns, buf.tell()))
        cb.num_messages += 1
        buf.write(
            _MESSAGE_HEAD.pack(_MESSAGE_OP, _MESSAGE_FIELDS + len(data), channel_id, seq, ns, ns)
        )
        buf.write(data)
        if buf.tell() > self._chunk_size:  # the Writer's __maybe_finalize_chunk
            self._finalize()


class _TailedFile:
    """The MCAP writer's output stream; the file on disk is always a complete MCAP.

    Bytes the writer emits are held until `commit()`, which writes them followed by
    `CLOSING_TAIL` in one positioned write where the previous tail began. A commit that
    fails (full disk) puts the previous tail back — bytes the file already had, so no
    new space is needed — and the file stays the one of the last good commit.
    """

    def __init__(self, f: IO[bytes]) -> None:
        self._f = f
        self._fd = f.fileno()
        self._pos = 0  # where the committed data ends (and the tail starts)
        self._buf = bytearray()

    def write(self, data: bytes) -> int:
        self._buf += data
        return len(data)

    def tell(self) -> int:
        return self._pos + len(self._buf)

    def flush(self) -> None:
        """The writer's flush: the Recorder commits at the points it chooses."""

    @property
    def pending(self) -> int:
        return len(self._buf)

    def _pwrite_all(self, data: bytes | memoryview, offset: int) -> None:
        view = memoryview(data)
        while view:
            n = os.pwrite(self._fd, view, offset)
            if n <= 0:
                raise OSError("short write")
            view, offset = view[n:], offset + n

    def commit(self, *, final: bool = False) -> None:
        """Write what is held (+ the tail unless `final`, the writer's own summary)."""
        if not self._buf and not final:
            return
        data = bytes(self._buf) if final else bytes(self._buf) + CLOSING_TAIL
        try:
            self._pwrite_all(data, self._pos)
            if final:
                os.ftruncate(self._fd, self._pos + len(data))
        except OSError:
            self.restore()
            raise
        self._pos += len(self._buf)
        self._buf.clear()

    def restore(self) -> None:
        """After a failed write: the last good commit's tail back, the torn rest cut off."""
        self._buf.clear()
        with contextlib.suppress(OSError):
            self._pwrite_all(CLOSING_TAIL, self._pos)
            os.ftruncate(self._fd, self._pos + len(CLOSING_TAIL))


def flight_log_problem(recorder: Recorder | None, open_error: str | None = None) -> str | None:
    """Why a flight must not start for want of its log (None: it may start).

    Pure, for the pre-flight gate: from the recorder the daemon holds (None when it could
    not be opened, `open_error` saying why) and the recorder's own failure state.
    """
    if recorder is None:
        return f"no flight log ({open_error or 'not opened'}; check daemon.flightlog_dir)"
    if recorder.failure is not None:
        return f"the flight log failed ({recorder.failure})"
    if recorder.closed:
        return "the flight log is closed"
    return None


# --------------------------------------------------------------------------- schemas

JsonSchema = dict[str, Any]
_NUM = {"type": "number"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}


def _vec(n: int = 3, doc: str = "") -> JsonSchema:
    s: dict[str, Any] = {
        "type": ["array", "null"],
        "items": {"type": "number"},
        "minItems": n,
        "maxItems": n,
    }
    if doc:
        s["description"] = doc
    return s


def _num(doc: str) -> JsonSchema:
    return {"type": ["number", "null"], "description": doc}


def _obj(title: str, props: dict[str, JsonSchema]) -> JsonSchema:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
    }


# The flight-log channels (docs/metrics.md reads them); a channel not listed gets a schema
# inferred from its first message. Producers may add fields (JSON schema allows extra properties).
CHANNEL_SCHEMAS: dict[str, JsonSchema] = {
    "/mocap/bodies": _obj(
        "falconryd.MocapBody",
        {
            "body": {"type": ["string", "integer"], "description": "role, name or NatNet id"},
            "x": _NUM,
            "y": _NUM,
            "z": _NUM,
            "qx": _NUM,
            "qy": _NUM,
            "qz": _NUM,
            "qw": _NUM,
            "valid": _BOOL,
        },
    ),
    "/scene": _obj(
        "falconryd.Scene",
        {
            "chest": _vec(doc="filtered chest position, world Z-up [m]"),
            "palm": _vec(doc="palm centre [m]"),
            "drone": _vec(doc="drone position [m]"),
            "drone_vel": _vec(doc="drone velocity [m/s]"),
            "d": _num("chest–palm distance [m]"),
            "r": _num("horizontal drone–chest distance [m]"),
        },
    ),
    "/truth": _obj(
        "falconryd.Truth",
        {
            "drone": _vec(doc="true drone position [m]"),
            "drone_vel": _vec(doc="true drone velocity [m/s]"),
            "drone_q": _vec(4, "true drone attitude, quaternion xyzw"),
            "drone_quat": _vec(4, "true drone attitude, quaternion xyzw (sim World.truth)"),
            "chest": _vec(doc="true chest position [m]"),
            "palm": _vec(doc="true palm centre [m]"),
            "facing": _vec(doc="unit facing direction of the user"),
        },
    ),
    "/gesture": _obj(
        "falconryd.Gesture",
        {"gesture": _STR, "d": _num("chest–palm distance [m]"), "d_rate": _num("[m/s]")},
    ),
    "/flight/state": _obj(
        "falconryd.FlightState",
        {
            "state": _STR,
            "prev": {"type": ["string", "null"]},
            "event": {"type": ["string", "null"]},
        },
    ),
    "/planner/reference": _obj(
        "falconryd.Reference",
        {
            "p": _vec(doc="reference position [m]"),
            "v": _vec(doc="reference velocity [m/s]"),
            "a": _vec(doc="reference acceleration [m/s²]"),
            "kind": _STR,
        },
    ),
    "/setpoint": _obj(
        "falconryd.Setpoint",
        {
            "kind": _STR,
            "position": _vec(),
            "velocity": _vec(),
            "yaw": _num("[rad]"),
        },
    ),
    "/safety/intervention": _obj(
        "falconryd.SafetyIntervention",
        {"kind": _STR, "reason": _STR, "value": {}},
    ),
    "/radio/telemetry": _obj("falconryd.Telemetry", {}),
    "/events": _obj("falconryd.Event", {"kind": _STR}),
    "/run": _obj(
        "falconryd.Run",
        {
            "scenario": {"type": ["string", "null"]},
            "seed": {"type": ["integer", "null"]},
            "planner": {"type": ["string", "null"]},
            "backend": {"type": ["string", "null"]},
            "config": {"type": "object"},
        },
    ),
}


def _infer(value: Any) -> JsonSchema:
    """A permissive JSON schema for `value` (used for channels not in CHANNEL_SCHEMAS)."""
    if isinstance(value, bool):
        return _BOOL
    if isinstance(value, (int, float, np.number)):
        return _NUM
    if isinstance(value, str):
        return _STR
    if isinstance(value, Mapping):
        return {"type": "object", "properties": {str(k): _infer(v) for k, v in value.items()}}
    if isinstance(value, (list, tuple, np.ndarray)):
        return {"type": "array"}
    return {}


# --------------------------------------------------------------------------- encoding


def _default(obj: Any) -> Any:
    """JSON for what json.dumps does not know: numpy, enums, sets."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    raise TypeError(f"cannot log a {type(obj).__name__}")


def _finite(obj: Any) -> Any:
    """`obj` with NaN/inf replaced by null (JSON has neither); numpy turned into lists."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, (np.ndarray, np.generic)):
        return _finite(obj.tolist())
    if isinstance(obj, enum.Enum):
        return _finite(obj.value)
    return obj


# Built once: json.dumps with options constructs a new encoder on every call.
_STRICT = json.JSONEncoder(default=_default, allow_nan=False, separators=(",", ":"))
_LENIENT = json.JSONEncoder(default=_default, separators=(",", ":"))


# orjson writes NaN and inf as null itself, enums and tuples as the stdlib path does, and
# numpy through `_default` (its own numpy option would print float32 shorter); about
# ten times faster than the stdlib (the recorder is on the mocap-rate path).
_ORJSON_OPTS = orjson.OPT_NON_STR_KEYS
_orjson_default = _default


def encode(msg: Mapping[str, Any]) -> bytes:
    """One message as compact JSON bytes (NaN → null, numpy → lists)."""
    return _encode(msg)[0]


def _encode(msg: Mapping[str, Any]) -> tuple[bytes, bool]:
    """`encode`, and whether orjson wrote the bytes (else the stdlib did)."""
    try:
        return orjson.dumps(msg, default=_orjson_default, option=_ORJSON_OPTS), True
    except orjson.JSONEncodeError:  # what orjson refuses: the stdlib path, with its errors
        pass
    try:
        return _STRICT.encode(msg).encode(), False
    except ValueError:  # a NaN or inf somewhere: rare, so only then walk the message
        return _LENIENT.encode(_finite(msg)).encode(), False


def _decode_array(data: bytes, orjson_made: bool) -> list[Any]:
    """A JSON array of kept messages as `json.loads` reads it. Bytes orjson wrote (ints
    within 64 bits, floats in shortest form, no NaN) orjson reads back to the same values in
    a third of the time; anything the stdlib wrote (an int beyond 64 bits, which orjson
    would read as a float) goes back through the stdlib."""
    if orjson_made:
        with contextlib.suppress(orjson.JSONDecodeError):
            return orjson.loads(data)  # type: ignore[no-any-return]
    return json.loads(data)  # type: ignore[no-any-return]


# --------------------------------------------------------------------------- recorder

# Queue items: a message is (channel, log_time_ns, t, data, sequence); a control item
# is (None, op, arg). Tuples keep the loop's side to one allocation per message.
_CHANNEL = "channel"  # arg: (channel, schema title, schema JSON bytes)
_FLUSH = "flush"
_DRAIN = "drain"  # arg: threading.Event, set once everything before it is written
_CLOSE = "close"

# Log time between two warnings about dropped messages (a full queue).
DROP_WARN_PERIOD_S = 5.0


def _check_time(channel: str, t: float) -> None:
    """A message's time must be finite and ≥ 0 (the comparison also rejects NaN)."""
    if not (t >= 0.0 and math.isfinite(t)):
        raise RecorderError(f"flight log {channel}: time must be finite and ≥ 0, got {t!r}")


def _encode_for(channel: str, msg: Mapping[str, Any]) -> tuple[bytes, bool]:
    """`_encode`, with a message that is not JSON-able named by its channel."""
    try:
        return _encode(msg)
    except TypeError as exc:
        raise RecorderError(f"flight log {channel}: {exc}") from None


class Recorder:
    """Writes a flight log (MCAP, JSON channels).

    `write(channel, t, msg)` is cheap (a few µs): it is called at mocap rate
    from the control loop's process. Use as a context manager or call close().
    Synchronous by default (lockstep: deterministic, no thread); `background=True`
    for the daemon. One caller thread per recorder.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: Mapping[str, Any] | None = None,
        *,
        flush_period_s: float = 0.5,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        keep: bool = False,
        background: bool = False,
        queue_size: int = 8192,
        close_timeout_s: float = 5.0,
        writer_period_s: float = 0.02,
        epoch_offset_ns: int | None = None,
    ) -> None:
        """`keep`: also keep every encoded message in memory, for `flight_log()`.

        `epoch_offset_ns`: the Unix time (ns) of t = 0 on the caller's clock; None: that
        of `time.monotonic` (the daemon's loop clock), read once here.

        `background`: a writer thread does the MCAP work (see the module doc);
        `queue_size` messages may wait for it, `close()` waits `close_timeout_s` for it.
        The thread takes what is queued every `writer_period_s` (0: wakes on every
        message). Batches, because a thread woken per message contends for the GIL
        with the caller at every write: measured write() p99 85 µs per-message against
        35 µs batched, p99.9 400–700 against 150 µs (bench/flightlog_write.py).
        """
        self.path = Path(path)
        self.flush_period_s = float(flush_period_s)
        if queue_size < 1:
            raise RecorderError(f"flight log queue_size must be ≥ 1, got {queue_size!r}")
        if not writer_period_s >= 0.0:
            raise RecorderError(f"flight log writer_period_s must be ≥ 0, got {writer_period_s!r}")
        self._period_s = float(writer_period_s)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] | None = open(self.path, "wb")  # noqa: SIM115 (owned until close)
        except OSError as exc:
            raise RecorderError(f"cannot create flight log {self.path}: {exc}") from None
        self._sink = _TailedFile(self._file)
        comp = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }
        if compression not in comp:
            self._file.close()
            raise RecorderError(f"flight log compression: expected one of {list(comp)}")
        self._writer = Writer(
            self._sink,  # type: ignore[arg-type]
            chunk_size=chunk_size,
            compression=comp[compression],
        )
        self._writer.start(profile="", library=f"falconryd {__version__}")
        self._append = _ChunkAppender.of(self._writer)
        # Writer side (the thread in background mode): topic → MCAP channel id.
        self._channel_ids: dict[str, int] = {}
        self._last_flush_t: float | None = None
        # Caller side: topics announced to the writer side.
        self._channels: set[str] = set()
        self._open = True
        self.count = 0  # messages accepted
        self.dropped = 0  # messages dropped on a full queue (background mode)
        self._seq = 0  # MCAP sequence, counting dropped ones too: a gap marks a drop
        self._next_drop_warn_t = -math.inf
        self._kept: dict[str, list[tuple[int, bytes]]] | None = {} if keep else None
        self._stdlib_made: set[str] = set()  # channels with a message the stdlib encoded
        self._metadata: dict[str, dict[str, str]] = {}
        # The one place times are stamped: log_time = round(t · 1e9) + this offset.
        if epoch_offset_ns is None:
            epoch_offset_ns = time.time_ns() - time.monotonic_ns()
        self.epoch_offset_ns = int(epoch_offset_ns)
        self._metadata[CLOCK_METADATA] = {"epoch_offset_ns": str(self.epoch_offset_ns)}
        self._writer.add_metadata(CLOCK_METADATA, self._metadata[CLOCK_METADATA])
        # Schemas a caller declared for its own channels (the Foxglove tap's well-known ones).
        self._declared: dict[str, JsonSchema] = {}
        if metadata:
            self._metadata["falconryd"] = {
                str(k): v if isinstance(v, str) else json.dumps(_finite(v), default=_default)
                for k, v in metadata.items()
            }
            self._writer.add_metadata("falconryd", self._metadata["falconryd"])
        self.lost = 0  # messages not recorded after the log failed
        self._writer.flush()  # the header and metadata reach the disk at once
        try:
            self._sink.commit()
        except OSError as exc:
            self._file.close()
            raise RecorderError(f"cannot write flight log {self.path}: {exc}") from None
        self.background = bool(background)
        self.close_timeout_s = float(close_timeout_s)
        self._queue_size = int(queue_size)
        # SimpleQueue: put/qsize are C calls (no lock dance on the loop); the bound is
        # enforced by the one producer through qsize().
        self._queue: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        if self.background:
            self._thread = threading.Thread(
                target=self._run, name=f"flightlog:{self.path.name}", daemon=True
            )
            self._thread.start()

    # -- the writer side (the caller's thread, or the writer thread in background mode)

    def _add_channel(self, channel: str, title: str, schema: bytes) -> None:
        sid = self._writer.register_schema(
            name=title, encoding=SchemaEncoding.JSONSchema, data=schema
        )
        self._channel_ids[channel] = self._writer.register_channel(
            topic=channel, message_encoding=MessageEncoding.JSON, schema_id=sid
        )

    def _add(self, channel: str, ns: int, t: float, data: bytes, seq: int) -> None:
        if self._append is not None:
            self._append.add(self._channel_ids[channel], ns, data, seq)
        else:
            self._writer.add_message(
                channel_id=self._channel_ids[channel],
                log_time=ns,
                data=data,
                publish_time=ns,
                sequence=seq,
            )
        if self._last_flush_t is None:
            self._last_flush_t = t
        elif t - self._last_flush_t >= self.flush_period_s:
            self._flush_chunk()
            self._last_flush_t = t
        elif self._sink.pending:  # a full chunk was closed: on disk with a tail at once
            self._sink.commit()

    def _flush_chunk(self) -> None:
        self._writer.flush()
        self._sink.commit()

    def _finish(self) -> None:
        assert self._file is not None
        try:
            self._writer.finish()
            self._sink.commit(final=True)
        finally:
            self._file.close()
            self._file = None

    def _fail(self, exc: BaseException) -> None:
        """The writer side failed (disk full, I/O error): keep the file readable, say so once."""
        self._error = exc
        if isinstance(exc, OSError):
            self._sink.restore()
        log.error(
            "flight log lost: %s: %s; the flight goes on, the file keeps what was flushed "
            "before (it opens in any MCAP reader)",
            self.path,
            exc,
        )

    @property
    def failure(self) -> str | None:
        """Why the log stopped recording (None while it records)."""
        if self._error is None:
            return None
        return f"{type(self._error).__name__}: {self._error}"

    def _run(self) -> None:
        """The writer thread: apply queued items in order until close."""
        q = self._queue
        period = self._period_s
        try:
            while True:
                if period > 0.0:
                    try:
                        item = q.get_nowait()
                    except queue.Empty:
                        time.sleep(period)
                        continue
                else:
                    item = q.get()
                if item[0] is not None:
                    self._add(*item)
                    continue
                op, arg = item[1], item[2]
                if op is _CHANNEL:
                    self._add_channel(*arg)
                elif op is _FLUSH:
                    self._flush_chunk()
                elif op is _DRAIN:
                    arg.set()
                elif op is _CLOSE:
                    self._finish()
                    return
        except BaseException as exc:  # reported by `failure`, `lost` and close()
            self._fail(exc)
            if self._file is not None:
                with contextlib.suppress(OSError):
                    self._file.close()  # what reached the file stays readable
                self._file = None

    # -- writing (the caller's side)

    def _announce(self, channel: str, msg: Mapping[str, Any]) -> None:
        if not channel or not isinstance(channel, str):
            raise RecorderError(f"flight log channel must be a non-empty string, got {channel!r}")
        schema = (
            self._declared.get(channel)
            or CHANNEL_SCHEMAS.get(channel)
            or _obj("falconryd" + channel.replace("/", "."), _infer(msg).get("properties", {}))
        )
        arg = (channel, schema["title"], json.dumps(schema).encode())
        if self.background:
            self._queue.put((None, _CHANNEL, arg))  # never dropped: one per channel
        else:
            self._add_channel(*arg)
        self._channels.add(channel)

    def declare(self, channel: str, schema: Mapping[str, Any]) -> None:
        """Use `schema` (a JSON schema with a "title": the MCAP schema name) for `channel`."""
        self._declared[channel] = dict(schema)

    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None:
        """Record `msg` (a JSON-able mapping) on `channel` at time `t` (s, ≥ 0)."""
        if not self._open:
            raise RecorderError(f"flight log {self.path} is closed (write to {channel})")
        if self._error is not None:  # already said once; the flight must not notice
            self.lost += 1
            return
        _check_time(channel, t)
        if channel not in self._channels:
            self._announce(channel, msg)
        data, by_orjson = _encode_for(channel, msg)
        if not by_orjson:
            self._stdlib_made.add(channel)
        ns = round(t * 1e9)
        seq = self._seq
        self._seq += 1
        if self.background:
            if self._queue.qsize() >= self._queue_size:
                self._drop(t)
                return
            self._queue.put((channel, ns + self.epoch_offset_ns, t, data, seq))
        else:
            try:
                self._add(channel, ns + self.epoch_offset_ns, t, data, seq)
            except OSError as exc:
                self._fail(exc)
                self.lost += 1
                return
        self.count += 1
        if self._kept is not None:
            self._kept.setdefault(channel, []).append((ns, data))

    def _drop(self, t: float) -> None:
        self.dropped += 1
        if t >= self._next_drop_warn_t:  # rate-limited in log time, like the flushes
            self._next_drop_warn_t = t + DROP_WARN_PERIOD_S
            log.warning(
                "flight log %s: writer behind (%d messages queued), %d dropped so far",
                self.path,
                self._queue.qsize(),
                self.dropped,
            )

    @property
    def pending(self) -> int:
        """Messages waiting for the writer thread (0 in synchronous mode)."""
        return self._queue.qsize()

    def flush(self) -> None:
        """Close the chunk in progress and push it to the OS (background: ask the writer)."""
        if not self._open:
            return
        if self.background:
            self._queue.put((None, _FLUSH, None))
        elif self._file is not None and self._error is None:
            try:
                self._flush_chunk()
            except OSError as exc:
                self._fail(exc)

    def drain(self, timeout_s: float | None = None) -> bool:
        """Wait until the writer has taken every message written so far (not a flush).

        True when it has (at once in synchronous mode); False on timeout or a stopped writer.
        """
        if not self.background:
            return True
        if self._error is not None or self._thread is None or not self._thread.is_alive():
            return False
        done = threading.Event()
        self._queue.put((None, _DRAIN, done))
        deadline = math.inf if timeout_s is None else time.monotonic() + timeout_s
        # In slices, so a writer that stops meanwhile ends the wait (it never sets `done`).
        while not done.wait(max(0.0, min(0.1, deadline - time.monotonic()))):
            if not self._thread.is_alive() or time.monotonic() >= deadline:
                return done.is_set()
        return True

    def close(self) -> None:
        """Write the summary and close the file (idempotent).

        Background mode: the writer drains the queue first; waits `close_timeout_s` for it.
        """
        if not self._open:
            return
        self._open = False
        if not self.background:
            if self._error is not None:
                if self._file is not None:
                    self._file.close()
                    self._file = None
                raise RecorderError(f"flight log {self.path}: the writer stopped: {self._error}")
            try:
                self._finish()
            except OSError as exc:
                self._fail(exc)
                raise RecorderError(f"flight log {self.path}: the writer stopped: {exc}") from None
            return
        assert self._thread is not None
        self._queue.put((None, _CLOSE, None))
        self._thread.join(self.close_timeout_s)
        if self._thread.is_alive():
            # It still owns the file and finishes it on its own; the log stays readable.
            log.error(
                "flight log %s: writer not done after %.1f s (%d messages queued)",
                self.path,
                self.close_timeout_s,
                self._queue.qsize(),
            )
        elif self._error is not None:
            raise RecorderError(f"flight log {self.path}: the writer stopped: {self._error}")

    def flight_log(self) -> FlightLog:
        """What `reader.load_log` would read back from this log so far, from memory.

        Needs `keep=True`. The kept bytes are the ones written to the file, decoded the
        same way (one JSON array per channel), so the result equals reading the file.
        """
        if self._kept is None:
            raise RecorderError(f"flight log {self.path}: opened without keep=True")
        return _kept_log(self.path, self._kept, self._metadata, self._stdlib_made)

    @property
    def closed(self) -> bool:
        return not self._open

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _kept_log(
    path: Path,
    kept: dict[str, list[tuple[int, bytes]]],
    metadata: dict[str, dict[str, str]],
    stdlib_made: set[str],
) -> FlightLog:
    """The FlightLog of kept (log time ns, JSON bytes) messages, as `reader.load_log` reads it."""
    channels = {}
    for topic, items in kept.items():
        items = sorted(items, key=lambda x: x[0])  # stable, as load_log's
        blob = b"[" + b",".join(d for _, d in items) + b"]"
        msgs = _decode_array(blob, orjson_made=topic not in stdlib_made)
        channels[topic] = ChannelData(topic, np.array([ns / 1e9 for ns, _ in items]), msgs)
    return FlightLog(path, channels, {k: dict(v) for k, v in metadata.items()})


class MemoryRecorder:
    """A flight log kept in memory only, for `flight_log()`: no file, no MCAP.

    For runs whose file nobody keeps (a battery's flights: their metrics are all
    that is read). Each message is checked and encoded as `Recorder.write` does and
    kept the same way, so `flight_log()` gives what the file would have given.
    """

    path = Path("(memory)")

    def __init__(self, *, epoch_offset_ns: int = 0) -> None:
        self.epoch_offset_ns = int(epoch_offset_ns)
        self._kept: dict[str, list[tuple[int, bytes]]] = {}
        self._stdlib_made: set[str] = set()
        self._metadata = {CLOCK_METADATA: {"epoch_offset_ns": str(self.epoch_offset_ns)}}
        self._open = True
        self.count = 0
        self.failure: str | None = None
        self.lost = self.dropped = 0

    def declare(self, channel: str, schema: Mapping[str, Any]) -> None:
        """Schemas are for the file's readers: nothing to do."""

    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None:
        """Keep `msg` on `channel` at time `t` (the checks and bytes of `Recorder.write`)."""
        if not self._open:
            raise RecorderError(f"in-memory flight log is closed (write to {channel})")
        if not channel or not isinstance(channel, str):
            raise RecorderError(f"flight log channel must be a non-empty string, got {channel!r}")
        _check_time(channel, t)
        data, by_orjson = _encode_for(channel, msg)
        if not by_orjson:
            self._stdlib_made.add(channel)
        self.count += 1
        kept = self._kept.get(channel)
        if kept is None:
            kept = self._kept[channel] = []
        kept.append((round(t * 1e9), data))

    def flush(self) -> None:
        """Nothing to flush."""

    def close(self) -> None:
        self._open = False

    @property
    def closed(self) -> bool:
        return not self._open

    def flight_log(self) -> FlightLog:
        """The kept messages as `reader.load_log` would read them from a file."""
        return _kept_log(self.path, self._kept, self._metadata, self._stdlib_made)
