"""MAVLink 2 as a codec: pymavlink's generated dialect, one datagram at a time, no I/O.

Both the backend (`mavlink_protocol.py`) and the simulated vehicle
(`sim/mavlink_vehicle.py`) use this. pymavlink's `MAVLink` object is used
only for `send` (packing into an in-memory sink: it keeps the sequence
number and signs) and `parse_buffer`; nothing of `mavutil`.

The v20 dialect module is imported directly, so packets are MAVLink 2
whatever `MAVLINK20` says. Parsing runs in pymavlink's robust mode: a bad
CRC, a bad prefix or a rejected signature comes back as `bad_data` and is
counted by reason, never raised. A UDP datagram holds whole packets, so
bytes left over after one (a truncated packet) are dropped rather than
glued to the next datagram.

Unsigned packets of messages without string fields (every message this
project sends at a rate) are packed here, not by pymavlink's `send`: the
same payload struct, header, CRC and sequence number without its
per-packet header and CRC objects — the same bytes
(`tests/test_mavlink_protocol.py` compares them with pymavlink's, message
by message).
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import operator
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from falconryd.errors import BackendError

# pymavlink's CRC function when fastcrc is there (what its x25crc calls), else its class.
_MCRF4XX: Callable[[bytes, int], int] | None = getattr(mavlink2, "mcrf4xx", None)
_HEADER2 = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, id
_CRC = struct.Struct("<H")
Layout = tuple[int, bytes, struct.Struct, Callable[[Any], tuple[Any, ...]], tuple[int, ...] | None]

# Signing timestamps count 10 µs units since 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400.0
SIGNING_KEY_LEN = 32


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp of a Unix time (10 µs ticks since 2015)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * 100_000))


def read_signing_key(path: str | Path) -> bytes:
    """The 32-byte key from a file holding it as 64 hex digits; BackendError naming the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise BackendError(f"radio.signing_key_file {str(p)!r}: cannot read it ({exc})") from exc
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != SIGNING_KEY_LEN:
        raise BackendError(
            f"radio.signing_key_file {str(p)!r}: expected {SIGNING_KEY_LEN} bytes as "
            f"{2 * SIGNING_KEY_LEN} hex digits, found {len(text)} characters"
        )
    return key


class _MAVLink(mavlink2.MAVLink):
    """pymavlink's MAVLink with the signature checked before the timestamp is trusted.

    pymavlink records a packet's timestamp for its stream before verifying the
    signature, so one forged packet with a far-future timestamp makes every
    genuine packet after it look replayed (a one-datagram denial of service on
    a signed link). The MAVLink 2 signing spec checks the signature first.
    """

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        s = self.signing
        assert s.secret_key is not None
        expected = hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        stream = (msgbuf[-13], srcSystem, srcComponent)  # (link id, system, component)
        stamp = int.from_bytes(msgbuf[-12:-6], "little")
        last = s.stream_timestamps.get(stream)
        if last is not None and stamp <= last:
            return False  # replayed (or reordered) packet
        if last is None and stamp + 60 * 100_000 < s.timestamp:
            return False  # a new stream more than a minute in the past
        s.stream_timestamps[stream] = stamp
        s.timestamp = max(s.timestamp, stamp)
        return True


class MavCodec:
    """One MAVLink 2 endpoint's packer and parser (sequence numbers, signing, error counts)."""

    def __init__(
        self,
        system_id: int,
        component_id: int,
        *,
        signing_key: bytes | None = None,
        link_id: int = 0,
        allow_unsigned: Iterable[int] = (),
        unix_offset_s: float | None = None,
        stream: bool = False,
    ) -> None:
        self._out: list[bytes] = []
        self.stream = stream  # a byte stream (serial) keeps partial packets for the next chunk
        self.mav = _MAVLink(self, system_id, component_id)
        self.mav.robust_parsing = True
        self.errors: Counter[str] = Counter()
        self.signed = signing_key is not None
        # now + unix_offset_s = Unix time, for signing timestamps that follow the clock.
        self._unix_offset_s = (
            time.time() - time.monotonic() if unix_offset_s is None else unix_offset_s
        )
        if signing_key is not None:
            if len(signing_key) != SIGNING_KEY_LEN:
                raise BackendError(f"MAVLink signing key must be 32 bytes, got {len(signing_key)}")
            s = self.mav.signing
            s.secret_key = bytes(signing_key)
            s.link_id = link_id
            s.sign_outgoing = True
            s.timestamp = signing_timestamp(time.monotonic() + self._unix_offset_s)
            allowed = frozenset(allow_unsigned)
            # Called by the parser for unsigned or badly signed packets: only these pass.
            s.allow_unsigned_callback = lambda _mav, msg_id: msg_id in allowed

    # pymavlink writes packed packets to its `file`: this object is that file.
    def write(self, data: bytes) -> None:
        self._out.append(bytes(data))

    def pack(self, msg: Any, now: float) -> bytes:
        """The wire bytes of one message (next sequence number, signed when signing is on)."""
        if self.signed:
            # pymavlink only adds 1 per packet; keep the stamp near real time as the spec asks.
            s = self.mav.signing
            s.timestamp = max(s.timestamp, signing_timestamp(now + self._unix_offset_s))
        else:
            layout = _layout(msg.__class__)  # (type(msg) of an Any: mypy calls it unhashable)
            if layout is not None:
                return self._pack_unsigned(msg, layout)
        self.mav.send(msg)
        return self._out.pop()

    def _pack_unsigned(self, msg: Any, layout: Layout) -> bytes:
        """pymavlink's MAVLink 2 `pack` + `send` of an unsigned packet, without its objects."""
        msg_id, crc_extra, payload_struct, fields, lengths = layout
        values: Sequence[Any]
        if lengths is None:  # no array fields: the ordered fields are the struct's values
            values = fields(msg)
        else:
            flat: list[Any] = []
            for v, n in zip(fields(msg), lengths, strict=True):
                if n:
                    flat.extend(v[:n])
                else:
                    flat.append(v)
            values = flat
        payload = payload_struct.pack(*values)
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:  # MAVLink 2 trims trailing zeros
            plen -= 1
        mav = self.mav
        head = _HEADER2.pack(
            253, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, msg_id & 0xFFFF, msg_id >> 16
        )
        buf = head + payload[:plen]
        if _MCRF4XX is not None:
            crc = _MCRF4XX(buf[1:] + crc_extra, 0xFFFF)
        else:
            x = mavlink2.x25crc(buf[1:])
            x.accumulate(crc_extra)
            crc = x.crc
        data = buf + _CRC.pack(crc)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(data)
        return data

    def parse(self, datagram: bytes) -> list[Any]:
        """The messages in one datagram; bad packets are counted in `errors` and skipped."""
        try:
            msgs = self.mav.parse_buffer(datagram) or []
        except Exception as exc:
            self.errors[f"parser: {type(exc).__name__}"] += 1
            msgs = []
        if not self.stream:
            if self.mav.buf_len():
                self.errors["truncated"] += 1
            self._reset_parser()
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                reason = str(getattr(m, "reason", "bad data"))
                self.errors["bad signature" if "signature" in reason else reason.split(" ")[0]] += 1
            else:
                good.append(m)
        return good

    def _reset_parser(self) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2


@functools.cache
def _layout(cls: type) -> Layout | None:
    """(id, CRC extra byte, payload struct, ordered fields getter, array lengths or None) of a
    message class whose generated `pack` is its struct of the ordered fields; None for string
    fields (and for anything but a generated message class)."""
    if "pack" not in vars(cls) or "char" in getattr(cls, "fieldtypes", ("char",)):
        return None
    names = cls.ordered_fieldnames  # type: ignore[attr-defined]
    lengths = tuple(cls.array_lengths)  # type: ignore[attr-defined]
    get = operator.attrgetter(*names)
    fields = get if len(names) > 1 else lambda m: (get(m),)  # one name: the value, not a tuple
    arrays = lengths if any(lengths) else None
    return (cls.id, bytes((cls.crc_extra,)), cls.unpacker, fields, arrays)  # type: ignore[attr-defined]


def command_name(command: int) -> str:
    """'MAV_CMD_NAV_TAKEOFF' for 22 (the number itself when unknown)."""
    entry = mavlink2.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    """'MAV_RESULT_DENIED' for 2."""
    entry = mavlink2.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


OnCommandResult = Callable[[int, int | None], None]


# PX4 custom modes (px4_custom_mode.h): HEARTBEAT.custom_mode = main << 16 | sub << 24.
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_READY = 1
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_LAND = 6

PX4_MODE_NAMES: dict[tuple[int, int], str] = {
    (1, 0): "MANUAL",
    (2, 0): "ALTCTL",
    (PX4_MAIN_POSCTL, 0): "POSCTL",
    (PX4_MAIN_AUTO, PX4_SUB_AUTO_READY): "AUTO.READY",
    (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF): "AUTO.TAKEOFF",
    (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER): "AUTO.LOITER",
    (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND): "AUTO.LAND",
    (PX4_MAIN_OFFBOARD, 0): "OFFBOARD",
}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of a PX4 main/sub mode."""
    return (main << 16) | (sub << 24)


def px4_mode_name(custom_mode: int) -> str:
    """'OFFBOARD', 'AUTO.LAND', ... of a HEARTBEAT.custom_mode."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return PX4_MODE_NAMES.get((main, sub)) or PX4_MODE_NAMES.get((main, 0)) or f"PX4 {main}.{sub}"


# SET_POSITION_TARGET_LOCAL_NED.type_mask bits (POSITION_TARGET_TYPEMASK): set = ignore.
IGNORE_POSITION = 0x007
IGNORE_VELOCITY = 0x038
IGNORE_ACCEL = 0x1C0
FORCE_SET = 0x200
IGNORE_YAW = 0x400
IGNORE_YAW_RATE = 0x800
MASK_POSITION_ONLY = 0x0DF8  # ignore velocity, acceleration, yaw, yaw rate
MASK_POSITION_YAW = 0x09F8
MASK_POSITION_VELOCITY_YAW = 0x09C0  # ignore acceleration, yaw rate
MASK_VELOCITY_YAW = 0x09C7
