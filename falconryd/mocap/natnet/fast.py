"""Fast paths for frames of rigid bodies only: decode for the Station, encode for the fake Motive.

Decode walks the frame layout of `sections.py` like the full decode, but builds
only the rigid bodies: from 4.1 every other section is skipped with its byte
count in O(1); 3.x/4.0 frames (no byte counts) are walked with each
section's `skip`, every bound checked.

Encode (`encode_rigid_body_frame`) packs a frame whose only content is rigid
bodies — what the simulated Motive streams at the mocap rate — with one
precompiled struct per (layout, body count): the same bytes as `encode` of
the equivalent `FrameOfData` (`tests/test_natnet_roundtrip.py` checks it).
"""

from __future__ import annotations

import functools
import struct
from typing import NamedTuple

from falconryd.mocap.natnet.messages import (
    MAX_PAYLOAD,
    MessageId,
    Quat4,
    Vec3,
    Version,
    check_version,
    is_sized,
)
from falconryd.mocap.natnet.sections import (
    AFTER_RIGID_BODIES,
    RIGID_BODIES,
    SECTIONS,
    Section,
    Skip,
)
from falconryd.mocap.natnet.wire import (
    I32,
    RB,
    SUFFIX3,
    SUFFIX3_TAG,
    SUFFIX41_TAG,
    I32x2,
    NatNetError,
    Reader,
    tuple_new,
)


class FastBody(NamedTuple):
    id: int
    position: Vec3
    orientation: Quat4
    mean_error: float
    valid: bool


class FastFrame(NamedTuple):
    frame_number: int
    timestamp_s: float
    bodies: list[FastBody]
    params: int


class FastFrameDecoder:
    """Rigid bodies and timing of a FRAMEOFDATA only (the module docstring).

    It checks the header length, every bound it reads through and the
    end-of-data tag. After each decode, `stamps` holds the frame's
    (mid-exposure, data-received, transmit) clock ticks for latency.
    """

    __slots__ = ("_sized", "stamps", "version")

    def __init__(self, version: Version = (4, 1)) -> None:
        self.version = check_version(version)
        self._sized = is_sized(self.version)
        self.stamps: tuple[int, int, int] = (0, 0, 0)

    def decode(self, data: bytes) -> FastFrame:
        n = len(data)
        if n < 8:
            raise NatNetError(f"frame datagram of {n} bytes is too short", 0)
        msg_id, n_bytes, frame_number = _FAST_HEAD.unpack_from(data, 0)
        if msg_id != MessageId.FRAMEOFDATA:
            raise NatNetError(f"message id {msg_id} is not FRAMEOFDATA", 0)
        if n_bytes != n - 4:
            raise NatNetError(f"header says {n_bytes} payload bytes, datagram has {n - 4}", 2)
        try:
            if self._sized:
                return self._decode_sized(data, n, frame_number)
            return self._decode_walk(data, n, frame_number)
        except struct.error:
            raise NatNetError("frame truncated", n) from None

    def _decode_sized(self, data: bytes, n: int, frame_number: int) -> FastFrame:
        # Every section header is (count, byte count); a negative value or one running past
        # the end raises (struct.error past the end becomes NatNetError in decode()).
        u2 = I32x2.unpack_from
        c1, s1 = u2(data, 8)  # marker sets
        pos = 16 + s1
        c2, s2 = u2(data, pos)  # legacy markers
        pos += 8 + s2
        count, size = u2(data, pos)  # rigid bodies
        if c1 < 0 or s1 < 0 or c2 < 0 or s2 < 0 or count < 0 or size != 38 * count:
            raise NatNetError("frame section header out of range", pos)
        pos += 8
        if pos + size > n:
            raise NatNetError(f"rigid body section of {size} bytes runs past the end", pos)
        flat = _rb_block(count).unpack_from(data, pos) if count else ()
        bodies = [
            tuple_new(FastBody, (flat[i], flat[i + 1 : i + 4], flat[i + 4 : i + 8], flat[i + 8],
                                 flat[i + 9] & 1 == 1))
            for i in range(0, 10 * count, 10)
        ]  # fmt: skip
        pos += size
        for _ in range(AFTER_RIGID_BODIES):  # skeletons, assets, labeled markers, plates, devices
            c, sz = u2(data, pos)
            if c < 0 or sz < 0:
                raise NatNetError(f"frame section count {c} / size {sz} out of range", pos)
            pos += 8 + sz
        if pos + 54 != n:  # suffix 50 bytes + end tag
            raise NatNetError(f"frame suffix expected 54 bytes, {n - pos} left", pos)
        _tc, _sub, ts, mid, rec, tx, _ps, _pf, params, tag = SUFFIX41_TAG.unpack_from(data, pos)
        if tag != 0:
            raise NatNetError("end-of-data tag is not 0", n - 4)
        self.stamps = (mid, rec, tx)
        return tuple_new(FastFrame, (frame_number, ts, bodies, params))

    def _decode_walk(self, data: bytes, n: int, frame_number: int) -> FastFrame:
        # 3.x/4.0 have no byte counts: walk the sections before and after the rigid bodies.
        r = Reader(data, 8, n)
        for what, item_min, skip in _WALK_BEFORE:
            skip(r, r.count(what, item_min))
        count = r.count(RIGID_BODIES.name, RIGID_BODIES.item_min)
        p = r.need(RB.size * count, "rigid bodies")
        bodies = [
            FastBody(t[0], t[1:4], t[4:8], t[8], bool(t[9] & 1))
            for t in RB.iter_unpack(memoryview(data)[p : p + RB.size * count])
        ]
        for what, item_min, skip in _WALK_AFTER:
            skip(r, r.count(what, item_min))
        if r.pos + SUFFIX3.size + 4 != n:
            raise r.fail(f"frame suffix expected {SUFFIX3.size + 4} bytes, {n - r.pos} left")
        _tc, _sub, ts, mid, rec, tx, params = SUFFIX3.unpack_from(data, r.pos)
        if I32.unpack_from(data, n - 4)[0] != 0:
            raise NatNetError("end-of-data tag is not 0", n - 4)
        self.stamps = (mid, rec, tx)
        return FastFrame(frame_number, ts, bodies, params)


_FAST_HEAD = struct.Struct("<HHi")


def _walk(sections: tuple[Section, ...]) -> tuple[tuple[str, int, Skip], ...]:
    """(name, smallest item, skip) of the sections a 3.x/4.0 frame has (assets, 4.1+, have no
    skip: 4.1+ frames skip by byte count)."""
    return tuple((s.name, s.item_min, s.skip) for s in sections if s.skip is not None)


_RB_AT = SECTIONS.index(RIGID_BODIES)
_WALK_BEFORE = _walk(SECTIONS[:_RB_AT])
_WALK_AFTER = _walk(SECTIONS[_RB_AT + 1 :])


@functools.lru_cache(maxsize=256)
def _rb_block(n: int) -> struct.Struct:
    """One precompiled struct for n consecutive rigid bodies."""
    return struct.Struct("<" + "iffffffffh" * n)


# --------------------------------------------------------------------------- encode

# Sections other than the rigid bodies, empty: (count) before 4.1, (count, bytes) from 4.1.
_BEFORE_RB = _RB_AT  # marker sets, legacy markers
_AFTER_RB_SIZED = AFTER_RIGID_BODIES  # skeletons, assets, labeled markers, plates, devices
_AFTER_RB_WALKED = len(_WALK_AFTER)  # the same without assets


@functools.lru_cache(maxsize=64)
def _frame_struct(sized: bool, n: int) -> struct.Struct:
    """Header, frame number, the sections (rigid bodies only) and suffix + end tag in one."""
    empty = "ii" if sized else "i"
    after = _AFTER_RB_SIZED if sized else _AFTER_RB_WALKED
    suffix = (SUFFIX41_TAG if sized else SUFFIX3_TAG).format.lstrip("<")
    rb = "ii" if sized else "i"
    return struct.Struct(
        "<HHi" + empty * _BEFORE_RB + rb + "iffffffffh" * n + empty * after + suffix
    )


def encode_rigid_body_frame(
    version: Version,
    frame_number: int,
    bodies: list[int | float],
    n: int,
    stamps: tuple[int, int, float, int, int, int],
    precision: tuple[int, int] = (0, 0),
    params: int = 0,
) -> bytes:
    """A FRAMEOFDATA datagram of `n` rigid bodies and nothing else.

    `bodies`: the n bodies' `RigidBody` fields one after the other (id, x, y, z, qx, qy,
    qz, qw, mean error, params); `stamps`: timecode, sub-frame, timestamp (s) and the
    mid-exposure, data-received and transmit ticks; `precision`: the 4.1+ precision
    timestamp (seconds, fraction). Raises NatNetError as `encode` does."""
    sized = is_sized(check_version(version))
    st = _frame_struct(sized, n)
    size = st.size - 4
    if size > MAX_PAYLOAD:
        raise NatNetError(f"FrameOfData payload of {size} bytes exceeds {MAX_PAYLOAD}")
    head: tuple[int, ...]
    if sized:
        head = (MessageId.FRAMEOFDATA, size, frame_number, 0, 0, 0, 0, n, 38 * n)
        tail = (0, 0) * _AFTER_RB_SIZED + stamps + precision + (params, 0)
    else:
        head = (MessageId.FRAMEOFDATA, size, frame_number, 0, 0, n)
        tail = (0,) * _AFTER_RB_WALKED + stamps + (params, 0)
    try:
        return st.pack(*head, *bodies, *tail)
    except struct.error as exc:
        raise NatNetError(f"cannot encode FrameOfData: {exc}") from None
