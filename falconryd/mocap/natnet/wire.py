"""The byte level every part of the NatNet codec shares: structs, the bounded reader, C strings.

Offsets are datagram offsets, so every `NatNetError` names the byte where a
datagram went wrong.
"""

from __future__ import annotations

import struct
from itertools import repeat
from typing import Any

from falconryd.errors import FalconrydError


class NatNetError(FalconrydError):
    """A datagram is not valid NatNet (or a message cannot be encoded); says what and where."""

    def __init__(self, message: str, offset: int | None = None) -> None:
        self.offset = offset
        super().__init__(message if offset is None else f"{message} (at byte {offset})")


HEADER = struct.Struct("<HH")  # message id, payload bytes
I32 = struct.Struct("<i")
I32x2 = struct.Struct("<ii")
U64 = struct.Struct("<Q")
U64x2 = struct.Struct("<QQ")
F32 = struct.Struct("<f")
VEC3 = struct.Struct("<fff")
QUAT = struct.Struct("<ffff")
VERSION = struct.Struct("<BBBB")
RB = struct.Struct("<iffffffffh")  # id, x y z, qx qy qz qw, mean error, params: 38 B
LM = struct.Struct("<iffffhf")  # id, x y z, size, params, residual: 26 B
SUFFIX3 = struct.Struct("<IIdQQQh")  # timecode, sub, timestamp, 3 stamps, params
SUFFIX41 = struct.Struct("<IIdQQQIIh")  # + precision seconds, fraction
SUFFIX3_TAG = struct.Struct("<IIdQQQhi")  # the suffix and the end-of-data tag
SUFFIX41_TAG = struct.Struct("<IIdQQQIIhi")
SERVER_TAIL = struct.Struct("<QH?4B")  # clock Hz, data port, multicast, group
RBDESC_HEAD = struct.Struct("<iifff")  # id, parent, offset
MARKER_DESC = struct.Struct("<iffffh")  # id, position, size, params (after the name)

SENDER_NAME_BYTES = 256
SENDER_BYTES = SENDER_NAME_BYTES + 8  # name[256], app version[4], NatNet version[4]

# Hot records are built with tuple.__new__(cls, values) mapped in C: no Python frame per
# rigid body or marker (NamedTuple's own __new__ is Python code).
tuple_new = tuple.__new__


class Reader:
    """Bounds-checked cursor over one datagram; offsets are datagram offsets."""

    __slots__ = ("buf", "end", "mv", "pos")

    def __init__(self, buf: bytes, pos: int, end: int) -> None:
        self.buf = buf
        self.mv = memoryview(buf)
        self.pos = pos
        self.end = end

    def fail(self, what: str, at: int | None = None) -> NatNetError:
        return NatNetError(what, self.pos if at is None else at)

    def need(self, n: int, what: str) -> int:
        p = self.pos
        if p + n > self.end:
            raise self.fail(f"truncated {what}: need {n} bytes, {self.end - p} left")
        self.pos = p + n
        return p

    def unpack(self, st: struct.Struct, what: str) -> tuple[Any, ...]:
        p = self.pos
        if p + st.size > self.end:
            self.need(st.size, what)  # raises with the message
        self.pos = p + st.size
        return st.unpack_from(self.buf, p)

    def i32(self, what: str) -> int:
        p = self.pos
        if p + 4 > self.end:
            self.need(4, what)
        self.pos = p + 4
        value: int = I32.unpack_from(self.buf, p)[0]
        return value

    def count(self, what: str, item_min: int) -> int:
        """A count, checked against the bytes left before anything is allocated."""
        at = self.pos
        if at + 4 > self.end:
            self.need(4, what + " count")
        n: int = I32.unpack_from(self.buf, at)[0]
        self.pos = at + 4
        if n < 0 or n * item_min > self.end - self.pos:
            raise self.bad_count(what, n, item_min, at)
        return n

    def bad_count(self, what: str, n: int, item_min: int, at: int) -> NatNetError:
        if n < 0:
            return self.fail(f"negative {what} count {n}", at)
        return self.fail(
            f"{what} count {n} needs at least {n * item_min} bytes, "
            f"only {self.end - self.pos} left",
            at,
        )

    def string(self, what: str) -> str:
        p = self.pos
        z = self.buf.find(b"\0", p, self.end)
        if z < 0:
            raise self.fail(f"unterminated {what} string")
        self.pos = z + 1
        try:
            return self.buf[p:z].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise self.fail(f"{what} is not UTF-8 ({exc.reason})", p + exc.start) from None

    def records(
        self, st: struct.Struct, n: int, make: type[tuple[Any, ...]] | None, what: str
    ) -> tuple[Any, ...]:
        """n fixed-size records as `make` NamedTuples (None: plain tuples)."""
        if not n:
            return ()
        k = st.size * n
        p = self.pos
        if p + k > self.end:
            self.need(k, what)
        self.pos = p + k
        it = st.iter_unpack(self.mv[p : p + k])
        return tuple(it) if make is None else tuple(map(tuple_new, repeat(make), it))

    def rest(self) -> bytes:
        """Everything left, verbatim."""
        rest = self.buf[self.pos : self.end]
        self.pos = self.end
        return rest

    def end_section(self, start: int, size: int, what: str) -> None:
        if size >= 0 and self.pos - start != size:
            raise self.fail(
                f"{what} byte count says {size}, content is {self.pos - start} bytes", start - 4
            )


def cstr(s: str, what: str) -> bytes:
    """`s` as a NUL-terminated UTF-8 string; NatNetError if it holds a NUL."""
    b = s.encode("utf-8")
    if b"\0" in b:
        raise NatNetError(f"{what} {s!r} contains a NUL character")
    return b + b"\0"
