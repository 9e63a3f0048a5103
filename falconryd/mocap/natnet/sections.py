"""The layout of a FRAMEOFDATA: its sections in order, how to read each and how to skip it.

Both decoders walk this one table: the full decode (`decode.py`) reads every
section into records; the fast decode (`fast.py`) reads the rigid bodies and
skips the rest — by the 4.1+ byte counts in O(1), or by walking the 3.x/4.0
items with each row's `skip`, which checks every bound it passes without
building anything.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from itertools import repeat
from typing import Any, NamedTuple

from falconryd.mocap.natnet.messages import (
    AnalogDevice,
    Asset,
    LabeledMarker,
    MarkerSet,
    RigidBody,
    Skeleton,
)
from falconryd.mocap.natnet.wire import LM, RB, VEC3, I32x2, NatNetError, Reader, tuple_new

Items = Callable[[Reader, int], tuple[Any, ...]]  # n items of a variable-size section
Skip = Callable[[Reader, int], None]  # past n items, every bound checked, nothing built


class Section(NamedTuple):
    """One section of a frame: `count` items of at least `item_min` bytes each."""

    name: str
    item_min: int
    st: struct.Struct | None  # fixed-size records of this struct ...
    make: type[tuple[Any, ...]] | None  # ... as this NamedTuple (None: plain tuples)
    items: Items | None  # variable-size items (st is None)
    skip: Skip | None  # None: only in 4.1+ frames, which the byte counts skip
    since_41: bool = False  # absent before bitstream 4.1


def _marker_sets(r: Reader, n: int) -> tuple[MarkerSet, ...]:
    out = []
    for _ in range(n):
        name = r.string("marker set name")
        m = r.count("marker", 12)
        out.append(MarkerSet(name, r.records(VEC3, m, None, "marker set markers")))
    return tuple(out)


def _skip_marker_sets(r: Reader, n: int) -> None:
    for _ in range(n):
        z = r.buf.find(b"\0", r.pos, r.end)
        if z < 0:
            raise r.fail("unterminated marker set name")
        r.pos = z + 1
        r.need(12 * r.count("marker", 12), "marker set markers")


def _skeletons(r: Reader, n: int) -> tuple[Skeleton, ...]:
    out = []
    for _ in range(n):
        sid = r.i32("skeleton id")
        m = r.count("skeleton rigid body", RB.size)
        out.append(Skeleton(sid, r.records(RB, m, RigidBody, "skeleton rigid bodies")))
    return tuple(out)


def _skip_skeletons(r: Reader, n: int) -> None:
    for _ in range(n):
        r.need(4, "skeleton id")
        r.need(RB.size * r.count("skeleton rigid body", RB.size), "skeleton rigid bodies")


def _assets(r: Reader, n: int) -> tuple[Asset, ...]:
    out = []
    for _ in range(n):
        aid = r.i32("asset id")
        m = r.count("asset rigid body", RB.size)
        rbs = r.records(RB, m, RigidBody, "asset rigid bodies")
        m = r.count("asset marker", LM.size)
        out.append(Asset(aid, rbs, r.records(LM, m, LabeledMarker, "asset markers")))
    return tuple(out)


def _analog(what: str) -> Items:
    def items(r: Reader, n: int) -> tuple[AnalogDevice, ...]:
        out = []
        for _ in range(n):
            did = r.i32(f"{what} id")
            nch = r.count(f"{what} channel", 4)
            chans = []
            for _ in range(nch):
                nf = r.count(f"{what} channel frame", 4)
                p = r.need(4 * nf, f"{what} channel samples")
                chans.append(struct.unpack_from(f"<{nf}f", r.buf, p) if nf else ())
            out.append(AnalogDevice(did, tuple(chans)))
        return tuple(out)

    return items


def _skip_analog(what: str) -> Skip:
    def skip(r: Reader, n: int) -> None:
        for _ in range(n):
            r.need(4, f"{what} id")
            for _ in range(r.count(f"{what} channel", 4)):
                r.need(4 * r.count(f"{what} channel frame", 4), f"{what} samples")

    return skip


def _skip_fixed(st: struct.Struct, what: str) -> Skip:
    def skip(r: Reader, n: int) -> None:
        r.need(st.size * n, what)

    return skip


SECTIONS: tuple[Section, ...] = (
    Section("marker set", 5, None, None, _marker_sets, _skip_marker_sets),
    Section("legacy marker", 12, VEC3, None, None, _skip_fixed(VEC3, "legacy markers")),
    Section("rigid body", RB.size, RB, RigidBody, None, _skip_fixed(RB, "rigid bodies")),
    Section("skeleton", 8, None, None, _skeletons, _skip_skeletons),
    Section("asset", 12, None, None, _assets, None, since_41=True),
    Section("labeled marker", LM.size, LM, LabeledMarker, None, _skip_fixed(LM, "labeled markers")),
    Section("force plate", 8, None, None, _analog("force plate"), _skip_analog("force plate")),
    Section("device", 8, None, None, _analog("device"), _skip_analog("device")),
)
RIGID_BODIES = SECTIONS[2]
LABELED_MARKERS = SECTIONS[5]
assert RIGID_BODIES.name == "rigid body" and LABELED_MARKERS.name == "labeled marker"
# What the fast decode skips after the rigid bodies (4.1+: by byte count).
AFTER_RIGID_BODIES = len(SECTIONS) - SECTIONS.index(RIGID_BODIES) - 1


def read_sized(
    buf: bytes, pos: int, end: int, mv: memoryview, specs: tuple[Section, ...]
) -> tuple[list[Any], int]:
    """Consecutive 4.1+ sections: (count, byte count, items) each, every bound checked."""
    out: list[Any] = []
    what, at = specs[0].name, pos
    try:
        for what, item_min, st, make, items, _skip, _since in specs:
            at = pos
            n, size = I32x2.unpack_from(buf, pos)
            pos += 8
            if not n and not size:
                out.append(())
                continue
            if size < 0 or size > end - pos:
                raise NatNetError(f"{what} byte count {size} out of range ({end - pos} left)", at)
            if n < 0 or n * item_min > size:
                raise Reader(buf, pos, end).bad_count(what, n, item_min, at)
            if st is not None:
                k = st.size * n
                it = st.iter_unpack(mv[pos : pos + k])
                out.append(tuple(it) if make is None else tuple(map(tuple_new, repeat(make), it)))
                pos += k
            else:
                assert items is not None
                r = Reader(buf, pos, end)
                out.append(items(r, n))
                pos = r.pos
            if pos - at - 8 != size:
                raise NatNetError(
                    f"{what} section byte count says {size}, content is {pos - at - 8} bytes", at
                )
    except struct.error:  # only a section header read can run past the end
        raise NatNetError(f"truncated {what} section header ({end - at} bytes left)", at) from None
    return out, pos
