"""Sans-IO NatNet codec (OptiTrack Motive streaming protocol), bitstream versions 3.0 to 4.2.

`decode(data, version)` turns one UDP datagram into a message object and
`encode(msg, version)` turns it back into the exact bytes. Only FRAMEOFDATA
and MODELDEF depend on the bitstream version.

Decoding is total and bounded: any byte string gives a message or a
`NatNetError` naming what is wrong and the byte offset in the datagram.
Every count is checked against the bytes left (times the smallest possible
item size) before anything is allocated, the header's payload length must
match the datagram, 4.1+ section byte counts must match their content, and a
frame must end with the zero end-of-data tag.

Layout (little endian) from the NatNet SDK's `PacketClient.cpp` and
`NatNetTypes.h`: header `u16 message id, u16 payload bytes`. Frames hold, in
order, marker sets, legacy "other" markers, rigid bodies (38 B each),
skeletons, assets (4.1+), labeled markers (26 B each), force plates, devices,
then the suffix (timecode, timestamp, three camera clock stamps, 4.1+
precision timestamp, params, end tag). From 4.1 each section count is
followed by the section's byte count, which `FastFrameDecoder` uses to skip
what the daemon does not need in O(1).

Hot repeated records (rigid bodies, markers) are NamedTuples filled with
`struct.iter_unpack`, which keeps the full decode fast.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass
from enum import IntEnum
from itertools import repeat
from typing import Any, NamedTuple

from falconryd.errors import FalconrydError

Version = tuple[int, int]
Vec3 = tuple[float, float, float]
Quat4 = tuple[float, float, float, float]
Version4 = tuple[int, int, int, int]

SUPPORTED_VERSIONS: tuple[Version, ...] = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))
MAX_PAYLOAD = 0xFFFF  # the header's u16 payload length


class NatNetError(FalconrydError):
    """A datagram is not valid NatNet (or a message cannot be encoded); says what and where."""

    def __init__(self, message: str, offset: int | None = None) -> None:
        self.offset = offset
        super().__init__(message if offset is None else f"{message} (at byte {offset})")


class MessageId(IntEnum):
    CONNECT = 0
    SERVERINFO = 1
    REQUEST = 2
    RESPONSE = 3
    REQUEST_MODELDEF = 4
    MODELDEF = 5
    REQUEST_FRAMEOFDATA = 6
    FRAMEOFDATA = 7
    MESSAGESTRING = 8
    DISCONNECT = 9
    KEEPALIVE = 10
    ECHOREQUEST = 12
    ECHORESPONSE = 13
    DISCOVERY = 14
    UNRECOGNIZED_REQUEST = 100


class DescriptionType(IntEnum):
    MARKER_SET = 0
    RIGID_BODY = 1
    SKELETON = 2
    FORCE_PLATE = 3
    DEVICE = 4
    CAMERA = 5
    ASSET = 6


# --------------------------------------------------------------------------- structs

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_I32x2 = struct.Struct("<ii")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_U64x2 = struct.Struct("<QQ")
_F32 = struct.Struct("<f")
_VEC3 = struct.Struct("<fff")
_QUAT = struct.Struct("<ffff")
_VERSION = struct.Struct("<BBBB")
_RB = struct.Struct("<iffffffffh")  # id, x y z, qx qy qz qw, mean error, params: 38 B
_LM = struct.Struct("<iffffhf")  # id, x y z, size, params, residual: 26 B
_SUFFIX3 = struct.Struct("<IIdQQQh")  # timecode, sub, timestamp, 3 stamps, params
_SUFFIX41 = struct.Struct("<IIdQQQIIh")  # + precision seconds, fraction
_SERVER_TAIL = struct.Struct("<QH?4B")  # clock Hz, data port, multicast, group
_RBDESC_HEAD = struct.Struct("<iifff")  # id, parent, offset
_MARKER_DESC = struct.Struct("<iffffh")  # id, position, size, params (after the name)

SENDER_NAME_BYTES = 256
SENDER_BYTES = SENDER_NAME_BYTES + 8  # name[256], app version[4], NatNet version[4]


# --------------------------------------------------------------------------- records


class RigidBody(NamedTuple):
    """One rigid body of a frame (Motive's frame: Y-up unless set to Z-up)."""

    id: int
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float
    mean_error: float = 0.0
    params: int = 1

    @property
    def position(self) -> Vec3:
        return (self.x, self.y, self.z)

    @property
    def orientation(self) -> Quat4:
        return (self.qx, self.qy, self.qz, self.qw)

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & 0x01)


class LabeledMarker(NamedTuple):
    """A labeled marker: id = model id << 16 | marker id."""

    id: int
    x: float
    y: float
    z: float
    size: float
    params: int = 0
    residual: float = 0.0

    @property
    def model_id(self) -> int:
        return (self.id >> 16) & 0xFFFF

    @property
    def marker_id(self) -> int:
        return self.id & 0xFFFF

    @property
    def position(self) -> Vec3:
        return (self.x, self.y, self.z)

    @property
    def occluded(self) -> bool:
        return bool(self.params & 0x01)

    @property
    def point_cloud_solved(self) -> bool:
        return bool(self.params & 0x02)

    @property
    def model_solved(self) -> bool:
        return bool(self.params & 0x04)

    @property
    def unlabeled(self) -> bool:
        return bool(self.params & 0x10)


class MarkerSet(NamedTuple):
    name: str
    markers: tuple[Vec3, ...]


class Skeleton(NamedTuple):
    id: int
    rigid_bodies: tuple[RigidBody, ...]


class Asset(NamedTuple):
    id: int
    rigid_bodies: tuple[RigidBody, ...]
    markers: tuple[LabeledMarker, ...]


class AnalogDevice(NamedTuple):
    """A force plate or device: per channel, the analog samples of this mocap frame."""

    id: int
    channels: tuple[tuple[float, ...], ...]


# --------------------------------------------------------------------------- messages


class FrameOfData(NamedTuple):
    """One FRAMEOFDATA (a NamedTuple: cheap to build, 50 µs matter at 360 Hz)."""

    frame_number: int
    marker_sets: tuple[MarkerSet, ...] = ()
    legacy_markers: tuple[Vec3, ...] = ()
    rigid_bodies: tuple[RigidBody, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()  # 4.1+
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogDevice, ...] = ()
    devices: tuple[AnalogDevice, ...] = ()
    timecode: int = 0
    timecode_sub: int = 0
    timestamp: float = 0.0
    stamp_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_s: int = 0  # 4.1+
    precision_timestamp_frac: int = 0  # 4.1+
    params: int = 0

    @property
    def is_recording(self) -> bool:
        return bool(self.params & 0x01)

    @property
    def tracked_models_changed(self) -> bool:
        return bool(self.params & 0x02)


@dataclass(frozen=True, slots=True)
class RigidBodyMarker:
    position: Vec3
    active_label: int = 0
    name: str = ""  # 4.0+


@dataclass(frozen=True, slots=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class RigidBodyDescription:
    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    markers: tuple[RigidBodyMarker, ...] = ()
    rotation: Quat4 = (0.0, 0.0, 0.0, 1.0)  # 4.2+ rotation offset


@dataclass(frozen=True, slots=True)
class SkeletonDescription:
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()


@dataclass(frozen=True, slots=True)
class ForcePlateDescription:
    id: int
    serial: str
    width: float
    length: float
    origin: Vec3
    calibration: tuple[float, ...]  # 12×12 row-major
    corners: tuple[float, ...]  # 4×3
    plate_type: int
    channel_data_type: int
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class DeviceDescription:
    id: int
    name: str
    serial: str
    device_type: int
    channel_data_type: int
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class CameraDescription:
    name: str
    position: Vec3
    orientation: Quat4


@dataclass(frozen=True, slots=True)
class MarkerDescription:
    name: str
    id: int
    position: Vec3
    size: float
    params: int = 0


@dataclass(frozen=True, slots=True)
class AssetDescription:
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()
    markers: tuple[MarkerDescription, ...] = ()


@dataclass(frozen=True, slots=True)
class UnknownDescription:
    """A 4.1+ description of a type this codec does not know, kept as bytes (it is sized)."""

    type_id: int
    data: bytes


Description = (
    MarkerSetDescription
    | RigidBodyDescription
    | SkeletonDescription
    | ForcePlateDescription
    | DeviceDescription
    | CameraDescription
    | AssetDescription
    | UnknownDescription
)


@dataclass(frozen=True, slots=True)
class ModelDef:
    descriptions: tuple[Description, ...] = ()

    def rigid_bodies(self) -> dict[str, int]:
        """Top-level rigid-body names → streaming ids."""
        return {d.name: d.id for d in self.descriptions if isinstance(d, RigidBodyDescription)}


@dataclass(frozen=True, slots=True)
class ServerInfo:
    """Motive's SERVERINFO: who it is, which NatNet it speaks, its clock, how it streams."""

    app_name: str = "Motive"
    app_version: Version4 = (3, 1, 0, 0)
    natnet_version: Version4 = (4, 1, 0, 0)
    clock_frequency_hz: int = 10_000_000
    data_port: int = 1511
    multicast: bool = True
    multicast_group: str = "239.255.42.99"
    name_padding: bytes = b""  # bytes after the name's NUL (Motive leaves stale memory there)
    extra: bytes = b""  # anything after the known fields


@dataclass(frozen=True, slots=True)
class Sender:
    """The 264-byte sender block of CONNECT and DISCOVERY."""

    app_name: str
    app_version: Version4
    natnet_version: Version4
    name_padding: bytes = b""


@dataclass(frozen=True, slots=True)
class Connect:
    """CONNECT: clients send 0 to 273 payload bytes; kept verbatim, parsed on demand."""

    payload: bytes = b""

    @classmethod
    def make(
        cls,
        app_name: str = "falconryd",
        app_version: Version4 = (0, 1, 0, 0),
        natnet_version: Version4 = (4, 1, 0, 0),
        options: bytes = b"",
    ) -> Connect:
        return cls(_pack_sender(Sender(app_name, app_version, natnet_version)) + options)

    @property
    def sender(self) -> Sender | None:
        """The sender block, when the payload has one and it parses."""
        return _try_sender(self.payload)


@dataclass(frozen=True, slots=True)
class Discovery:
    payload: bytes = b""

    @property
    def sender(self) -> Sender | None:
        return _try_sender(self.payload)


@dataclass(frozen=True, slots=True)
class Request:
    """A text command, e.g. 'Bitstream,4.1', 'FrameRate', 'TimelinePlay'."""

    command: str
    trailer: bytes = b""  # bytes after the NUL, kept for exact round trips


@dataclass(frozen=True, slots=True)
class Response:
    """Reply to a REQUEST: a 4-byte integer or a NUL-terminated text (raw payload kept)."""

    payload: bytes = b""

    @classmethod
    def of_text(cls, text: str) -> Response:
        return cls(_cstr(text, "response text"))

    @classmethod
    def of_int(cls, value: int) -> Response:
        return cls(_I32.pack(value))

    @property
    def value(self) -> int | None:
        return _I32.unpack(self.payload)[0] if len(self.payload) == 4 else None

    @property
    def as_float(self) -> float | None:
        """4-byte replies to 'FrameRate' and similar are float32."""
        return _F32.unpack(self.payload)[0] if len(self.payload) == 4 else None

    @property
    def text(self) -> str | None:
        end = self.payload.find(b"\0")
        if end < 0:
            return None
        try:
            return self.payload[:end].decode("utf-8")
        except UnicodeDecodeError:
            return None


@dataclass(frozen=True, slots=True)
class MessageString:
    text: str
    trailer: bytes = b""


@dataclass(frozen=True, slots=True)
class EchoRequest:
    timestamp: int  # client's clock, any unit; echoed back


@dataclass(frozen=True, slots=True)
class EchoResponse:
    request_timestamp: int
    server_timestamp: int  # server's high-resolution clock ticks


@dataclass(frozen=True, slots=True)
class RequestModelDef:
    pass


@dataclass(frozen=True, slots=True)
class RequestFrameOfData:
    pass


@dataclass(frozen=True, slots=True)
class KeepAlive:
    pass


@dataclass(frozen=True, slots=True)
class Disconnect:
    pass


@dataclass(frozen=True, slots=True)
class UnrecognizedRequest:
    payload: bytes = b""  # Motive echoes a sender block here


Message = (
    Connect
    | ServerInfo
    | Request
    | Response
    | RequestModelDef
    | ModelDef
    | RequestFrameOfData
    | FrameOfData
    | MessageString
    | Disconnect
    | KeepAlive
    | EchoRequest
    | EchoResponse
    | Discovery
    | UnrecognizedRequest
)


# --------------------------------------------------------------------------- versions


def parse_version(text: str) -> Version:
    """'4.1' → (4, 1); raises NatNetError for anything this codec does not speak."""
    try:
        major_s, minor_s = text.strip().split(".")[:2]
        v = (int(major_s), int(minor_s))
    except ValueError:
        raise NatNetError(f"NatNet version {text!r}: expected 'M.m', e.g. '4.1'") from None
    check_version(v)
    return v


def check_version(version: Version) -> Version:
    if tuple(version) not in SUPPORTED_VERSIONS:
        supported = ", ".join(f"{a}.{b}" for a, b in SUPPORTED_VERSIONS)
        raise NatNetError(f"NatNet version {version[0]}.{version[1]} not supported ({supported})")
    return (int(version[0]), int(version[1]))


def _sized(version: Version) -> bool:
    """4.1+: section and description byte counts, assets, precision timestamp."""
    return version >= (4, 1)


# --------------------------------------------------------------------------- reader


class _Reader:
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
        return _I32.unpack_from(self.buf, p)[0]

    def count(self, what: str, item_min: int) -> int:
        """A count, checked against the bytes left before anything is allocated."""
        at = self.pos
        if at + 4 > self.end:
            self.need(4, what + " count")
        n = _I32.unpack_from(self.buf, at)[0]
        self.pos = at + 4
        if n < 0 or n * item_min > self.end - self.pos:
            raise self._bad_count(what, n, item_min, at)
        return n

    def _bad_count(self, what: str, n: int, item_min: int, at: int) -> NatNetError:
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

    def records(self, st: struct.Struct, n: int, make: type | None, what: str) -> tuple:
        """n fixed-size records as `make` NamedTuples (None: plain tuples)."""
        if not n:
            return ()
        k = st.size * n
        p = self.pos
        if p + k > self.end:
            self.need(k, what)
        self.pos = p + k
        it = st.iter_unpack(self.mv[p : p + k])
        return tuple(it) if make is None else tuple(map(_tuple_new, repeat(make), it))

    def end_section(self, start: int, size: int, what: str) -> None:
        if size >= 0 and self.pos - start != size:
            raise self.fail(
                f"{what} byte count says {size}, content is {self.pos - start} bytes", start - 4
            )


# Hot records are built with tuple.__new__(cls, values) mapped in C: no Python frame per
# rigid body or marker (NamedTuple's own __new__ is Python code).
_tuple_new = tuple.__new__


# --------------------------------------------------------------------------- decode


def decode(data: bytes, version: Version = (4, 1)) -> Message:
    """One datagram → one message; raises NatNetError (only) on anything malformed."""
    if type(data) is not bytes:
        if not isinstance(data, bytearray | memoryview):
            raise NatNetError(f"expected bytes, got {type(data).__name__}")
        data = bytes(data)
    n = len(data)
    if n < 4:
        raise NatNetError(f"datagram of {n} bytes is shorter than the 4-byte header", 0)
    msg_id, n_bytes = _HEADER.unpack_from(data, 0)
    if n_bytes != n - 4:
        raise NatNetError(f"header says {n_bytes} payload bytes, datagram has {n - 4}", 2)
    if type(version) is not tuple:
        version = tuple(version)  # type: ignore[assignment]
    if msg_id == 7 and version >= (4, 1) and version in _OK_VERSIONS:
        msg, pos = _dec_frame_sized(data, n)  # the hot path, without a _Reader
    else:
        handler = _DECODERS.get(msg_id)
        if handler is None:
            raise NatNetError(f"unknown message id {msg_id}", 0)
        r = _Reader(data, 4, n)
        msg = handler(r, version)
        pos = r.pos
    if pos != n:
        name = MessageId(msg_id).name
        raise NatNetError(f"{n - pos} unexpected bytes after the {name} content", pos)
    return msg


def _dec_empty(cls: type) -> Callable[[_Reader, Version], Message]:
    def dec(r: _Reader, version: Version) -> Message:
        return cls()

    return dec


def _rest(r: _Reader) -> bytes:
    rest = r.buf[r.pos : r.end]
    r.pos = r.end
    return rest


def _dec_text(r: _Reader, what: str) -> tuple[str, bytes]:
    # Commands and messages are free text; NatNetLib sends binary bytes in some
    # ("service20,-1,\r\x08..."), so undecodable bytes survive as surrogates.
    p = r.pos
    z = r.buf.find(b"\0", p, r.end)
    if z < 0:
        raise r.fail(f"unterminated {what} string")
    text = r.buf[p:z].decode("utf-8", "surrogateescape")
    r.pos = z + 1
    return text, _rest(r)


def _ctext(s: str, what: str) -> bytes:
    b = s.encode("utf-8", "surrogateescape")
    if b"\0" in b:
        raise NatNetError(f"{what} {s!r} contains a NUL character")
    return b + b"\0"


def _try_sender(payload: bytes) -> Sender | None:
    if len(payload) < SENDER_BYTES:
        return None
    try:
        return _read_sender(_Reader(payload, 0, len(payload)))
    except NatNetError:
        return None


def _read_sender(r: _Reader) -> Sender:
    p = r.need(SENDER_NAME_BYTES, "sender name")
    field_ = r.buf[p : p + SENDER_NAME_BYTES]
    z = field_.find(b"\0")
    if z < 0:
        raise NatNetError("sender name has no NUL within its 256 bytes", p)
    try:
        name = field_[:z].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise NatNetError(f"sender name is not UTF-8 ({exc.reason})", p + exc.start) from None
    app = r.unpack(_VERSION, "application version")
    nat = r.unpack(_VERSION, "NatNet version")
    return Sender(name, app, nat, _strip_zeros(field_[z + 1 :]))


def _strip_zeros(b: bytes) -> bytes:
    return b.rstrip(b"\0")


def _dec_serverinfo(r: _Reader, version: Version) -> ServerInfo:
    s = _read_sender(r)
    if r.pos == r.end:  # NatNet < 3 servers stop here
        return ServerInfo(s.app_name, s.app_version, s.natnet_version, 0, 0, False, "0.0.0.0",
                          s.name_padding, b"")  # fmt: skip
    clock, port, mcast, a, b, c, d = r.unpack(_SERVER_TAIL, "server connection info")
    extra = r.buf[r.pos : r.end]
    r.pos = r.end
    return ServerInfo(s.app_name, s.app_version, s.natnet_version, clock, port, mcast,
                      f"{a}.{b}.{c}.{d}", s.name_padding, extra)  # fmt: skip


def _dec_connect(r: _Reader, version: Version) -> Connect:
    payload = r.buf[r.pos : r.end]
    r.pos = r.end
    return Connect(payload)


def _dec_discovery(r: _Reader, version: Version) -> Discovery:
    payload = r.buf[r.pos : r.end]
    r.pos = r.end
    return Discovery(payload)


def _dec_request(r: _Reader, version: Version) -> Request:
    return Request(*_dec_text(r, "request command"))


def _dec_response(r: _Reader, version: Version) -> Response:
    payload = r.buf[r.pos : r.end]
    r.pos = r.end
    return Response(payload)


def _dec_messagestring(r: _Reader, version: Version) -> MessageString:
    return MessageString(*_dec_text(r, "message"))


def _dec_echorequest(r: _Reader, version: Version) -> EchoRequest:
    return EchoRequest(r.unpack(_U64, "echo timestamp")[0])


def _dec_echoresponse(r: _Reader, version: Version) -> EchoResponse:
    return EchoResponse(*r.unpack(_U64x2, "echo timestamps"))


# ---- FRAMEOFDATA


_OK_VERSIONS = frozenset(SUPPORTED_VERSIONS)


def _marker_sets(r: _Reader, n: int) -> tuple[MarkerSet, ...]:
    out = []
    for _ in range(n):
        name = r.string("marker set name")
        m = r.count("marker", 12)
        out.append(MarkerSet(name, r.records(_VEC3, m, None, "marker set markers")))
    return tuple(out)


def _skeletons(r: _Reader, n: int) -> tuple[Skeleton, ...]:
    out = []
    for _ in range(n):
        sid = r.i32("skeleton id")
        m = r.count("skeleton rigid body", _RB.size)
        out.append(Skeleton(sid, r.records(_RB, m, RigidBody, "skeleton rigid bodies")))
    return tuple(out)


def _assets(r: _Reader, n: int) -> tuple[Asset, ...]:
    out = []
    for _ in range(n):
        aid = r.i32("asset id")
        m = r.count("asset rigid body", _RB.size)
        rbs = r.records(_RB, m, RigidBody, "asset rigid bodies")
        m = r.count("asset marker", _LM.size)
        out.append(Asset(aid, rbs, r.records(_LM, m, LabeledMarker, "asset markers")))
    return tuple(out)


def _analog(what: str) -> Callable[[_Reader, int], tuple[AnalogDevice, ...]]:
    def items(r: _Reader, n: int) -> tuple[AnalogDevice, ...]:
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


# The frame's sections in order: (name, smallest item in bytes, how to read the items) — a
# (struct, constructor) pair for fixed-size records, a function for the others, None for a
# section this version does not have.
_Section = tuple[str, int, Any]
_SECTIONS_41: tuple[_Section, ...] = (
    ("marker set", 5, _marker_sets),
    ("legacy marker", 12, (_VEC3, None)),
    ("rigid body", _RB.size, (_RB, RigidBody)),
    ("skeleton", 8, _skeletons),
    ("asset", 12, _assets),
    ("labeled marker", _LM.size, (_LM, LabeledMarker)),
    ("force plate", 8, _analog("force plate")),
    ("device", 8, _analog("device")),
)
_SECTIONS_3 = tuple((w, m, None if w == "asset" else k) for w, m, k in _SECTIONS_41)
_SUFFIX41_TAG = struct.Struct("<IIdQQQIIhi")
_SUFFIX3_TAG = struct.Struct("<IIdQQQhi")


_SECTIONS_41X = tuple(
    (w, m, k[0], k[1], None) if type(k) is tuple else (w, m, None, None, k)
    for w, m, k in _SECTIONS_41
)


def _dec_frame(r: _Reader, version: Version) -> FrameOfData:
    # Flat loops with the bounds checks inline: this runs for every frame at up to 360 Hz.
    if version not in _OK_VERSIONS:
        check_version(version)
    if version >= (4, 1):
        frame, r.pos = _dec_frame_sized(r.buf, r.end)
        return frame
    buf, end, mv = r.buf, r.end, r.mv
    i32 = _I32.unpack_from
    pos = r.pos
    if pos + 4 > end:
        r.need(4, "frame number")
    vals: list[Any] = [i32(buf, pos)[0]]
    pos += 4
    for what, item_min, kind in _SECTIONS_3:
        if kind is None:
            vals.append(())
            continue
        at = pos
        if pos + 4 > end:
            r.pos = pos
            r.need(4, what + " count")
        n = i32(buf, pos)[0]
        pos += 4
        if n < 0 or n * item_min > end - pos:
            r.pos = pos
            raise r._bad_count(what, n, item_min, at)
        if not n:
            vals.append(())
        elif type(kind) is tuple:
            st, make = kind
            k = st.size * n
            it = st.iter_unpack(mv[pos : pos + k])
            vals.append(tuple(it) if make is None else tuple(map(_tuple_new, repeat(make), it)))
            pos += k
        else:
            r.pos = pos
            vals.append(kind(r, n))
            pos = r.pos
    return _frame_suffix(r, pos, vals, _SUFFIX3_TAG)


def _dec_frame_sized(buf: bytes, end: int) -> tuple[FrameOfData, int]:
    """4.1+: every section is (count, byte count, items); the byte count bounds the items.

    Works on the datagram directly (a _Reader only for variable-size sections and errors);
    returns the frame and the offset after it. Pairs of empty sections — the usual marker
    sets + legacy markers, skeletons + assets, force plates + devices — are one comparison.
    """
    if end < 8:
        raise NatNetError(f"truncated frame number: need 4 bytes, {end - 4} left", 4)
    mv = memoryview(buf)
    frame_number = _I32.unpack_from(buf, 4)[0]
    if buf.startswith(_ZERO16, 8):
        head: list[Any] = [(), ()]
        pos = 24
    else:
        head, pos = _sections41(buf, 8, end, mv, _SECTIONS_41X[0:2])
    # rigid bodies: fixed 38-byte records, inline (the section the daemon lives on)
    if pos + 8 > end:
        raise NatNetError(f"truncated rigid body section header ({end - pos} bytes left)", pos)
    n, size = _I32x2.unpack_from(buf, pos)
    if n < 0 or size != 38 * n or size > end - pos - 8:
        _sections41(buf, pos, end, mv, _SECTIONS_41X[2:3])  # raises the precise error
        raise NatNetError(f"rigid body section count {n} / size {size} inconsistent", pos)
    pos += 8
    rbs = tuple(map(_tuple_new, repeat(RigidBody), _RB.iter_unpack(mv[pos : pos + size])))
    pos += size
    if buf.startswith(_ZERO16, pos):
        mid: list[Any] = [(), ()]
        pos += 16
    else:
        mid, pos = _sections41(buf, pos, end, mv, _SECTIONS_41X[3:5])
    # labeled markers: fixed 26-byte records, inline
    if pos + 8 > end:
        raise NatNetError(f"truncated labeled marker section header ({end - pos} bytes left)", pos)
    n, size = _I32x2.unpack_from(buf, pos)
    if n < 0 or size != 26 * n or size > end - pos - 8:
        _sections41(buf, pos, end, mv, _SECTIONS_41X[5:6])  # raises the precise error
        raise NatNetError(f"labeled marker section count {n} / size {size} inconsistent", pos)
    pos += 8
    lms = tuple(map(_tuple_new, repeat(LabeledMarker), _LM.iter_unpack(mv[pos : pos + size])))
    pos += size
    if buf.startswith(_ZERO16, pos):
        tail: list[Any] = [(), ()]
        pos += 16
    else:
        tail, pos = _sections41(buf, pos, end, mv, _SECTIONS_41X[6:8])
    if pos + 54 > end:
        raise NatNetError(f"truncated frame suffix: need 54 bytes, {end - pos} left", pos)
    t = _SUFFIX41_TAG.unpack_from(buf, pos)
    pos += 54
    if t[-1] != 0:
        raise NatNetError(f"end-of-data tag is {t[-1]}, expected 0", pos - 4)
    vals = (frame_number, *head, rbs, *mid, lms, *tail, *t[:-1])
    return _new_frame(FrameOfData, vals), pos


_ZERO16 = bytes(16)


def _sections41(
    buf: bytes, pos: int, end: int, mv: memoryview, specs: tuple
) -> tuple[list[Any], int]:
    """Consecutive 4.1+ sections: (count, byte count, items) each, every bound checked."""
    out: list[Any] = []
    what, at = specs[0][0], pos
    try:
        for what, item_min, st, make, items in specs:
            at = pos
            n, size = _I32x2.unpack_from(buf, pos)
            pos += 8
            if not n and not size:
                out.append(())
                continue
            if size < 0 or size > end - pos:
                raise NatNetError(f"{what} byte count {size} out of range ({end - pos} left)", at)
            if n < 0 or n * item_min > size:
                raise _Reader(buf, pos, end)._bad_count(what, n, item_min, at)
            if st is not None:
                k = st.size * n
                it = st.iter_unpack(mv[pos : pos + k])
                out.append(tuple(it) if make is None else tuple(map(_tuple_new, repeat(make), it)))
                pos += k
            else:
                r = _Reader(buf, pos, end)
                out.append(items(r, n))
                pos = r.pos
            if pos - at - 8 != size:
                raise NatNetError(
                    f"{what} section byte count says {size}, content is {pos - at - 8} bytes", at
                )
    except struct.error:  # only a section header read can run past the end
        raise NatNetError(f"truncated {what} section header ({end - at} bytes left)", at) from None
    return out, pos


def _frame_suffix(r: _Reader, pos: int, vals: list[Any], st: struct.Struct) -> FrameOfData:
    """3.x/4.0 suffix (no precision timestamp) and the end-of-data tag."""
    if pos + st.size > r.end:
        r.pos = pos
        r.need(st.size, "frame suffix and end-of-data tag")
    t = st.unpack_from(r.buf, pos)
    pos += st.size
    if t[-1] != 0:
        raise NatNetError(f"end-of-data tag is {t[-1]}, expected 0", pos - 4)
    vals.extend(t[:6])
    vals += (0, 0, t[6])
    r.pos = pos
    return _new_frame(FrameOfData, vals)


_new_frame = tuple.__new__


# ---- MODELDEF


def _dec_modeldef(r: _Reader, version: Version) -> ModelDef:
    check_version(version)
    sized = _sized(version)
    n = r.count("description", 8 if sized else 4)
    out: list[Description] = []
    for _ in range(n):
        at = r.pos
        type_id = r.i32("description type")
        size = -1
        if sized:
            size = r.i32("description byte count")
            if size < 0 or size > r.end - r.pos:
                raise NatNetError(f"description byte count {size} out of range", r.pos - 4)
        start = r.pos
        dec = _DESC_DECODERS.get(type_id)
        if dec is None:
            if size < 0:
                raise NatNetError(f"unknown description type {type_id}", at)
            p = r.need(size, "description")
            out.append(UnknownDescription(type_id, r.buf[p : p + size]))
            continue
        out.append(dec(r, version))
        r.end_section(start, size, f"{DescriptionType(type_id).name.lower()} description")
    return ModelDef(tuple(out))


def _dec_markerset_desc(r: _Reader, version: Version) -> MarkerSetDescription:
    name = r.string("marker set name")
    n = r.count("marker name", 1)
    return MarkerSetDescription(name, tuple(r.string("marker name") for _ in range(n)))


def _dec_rb_desc(r: _Reader, version: Version) -> RigidBodyDescription:
    name = r.string("rigid body name")
    rid, parent, ox, oy, oz = r.unpack(_RBDESC_HEAD, "rigid body description")
    rotation: Quat4 = (0.0, 0.0, 0.0, 1.0)
    if version >= (4, 2):
        rotation = r.unpack(_QUAT, "rigid body rotation offset")
    named = version >= (4, 0)
    n = r.count("rigid body marker", 16 + (1 if named else 0))
    positions = r.records(_VEC3, n, None, "rigid body marker offsets")
    p = r.need(4 * n, "rigid body marker labels")
    labels = struct.unpack_from(f"<{n}i", r.buf, p) if n else ()
    names = tuple(r.string("rigid body marker name") for _ in range(n)) if named else ("",) * n
    markers = tuple(RigidBodyMarker(positions[i], labels[i], names[i]) for i in range(n))
    return RigidBodyDescription(name, rid, parent, (ox, oy, oz), markers, rotation)


def _dec_skeleton_desc(r: _Reader, version: Version) -> SkeletonDescription:
    name = r.string("skeleton name")
    sid = r.i32("skeleton id")
    n = r.count("skeleton bone", 25)
    return SkeletonDescription(name, sid, tuple(_dec_rb_desc(r, version) for _ in range(n)))


def _dec_forceplate_desc(r: _Reader, version: Version) -> ForcePlateDescription:
    fid = r.i32("force plate id")
    serial = r.string("force plate serial")
    p = r.need(4 * (2 + 3 + 144 + 12), "force plate geometry")
    vals = struct.unpack_from("<161f", r.buf, p)
    plate_type, data_type = r.unpack(_I32x2, "force plate types")
    n = r.count("force plate channel name", 1)
    names = tuple(r.string("force plate channel name") for _ in range(n))
    return ForcePlateDescription(
        fid, serial, vals[0], vals[1], vals[2:5], vals[5:149], vals[149:161],
        plate_type, data_type, names,
    )  # fmt: skip


def _dec_device_desc(r: _Reader, version: Version) -> DeviceDescription:
    did = r.i32("device id")
    name = r.string("device name")
    serial = r.string("device serial")
    dtype, ctype = r.unpack(_I32x2, "device types")
    n = r.count("device channel name", 1)
    names = tuple(r.string("device channel name") for _ in range(n))
    return DeviceDescription(did, name, serial, dtype, ctype, names)


def _dec_camera_desc(r: _Reader, version: Version) -> CameraDescription:
    name = r.string("camera name")
    pos = r.unpack(_VEC3, "camera position")
    rot = r.unpack(_QUAT, "camera orientation")
    return CameraDescription(name, pos, rot)


def _dec_asset_desc(r: _Reader, version: Version) -> AssetDescription:
    name = r.string("asset name")
    atype, aid = r.unpack(_I32x2, "asset type and id")
    n = r.count("asset rigid body", 25)
    rbs = tuple(_dec_rb_desc(r, version) for _ in range(n))
    n = r.count("asset marker", 1 + _MARKER_DESC.size)
    markers = []
    for _ in range(n):
        mname = r.string("asset marker name")
        mid, x, y, z, size, params = r.unpack(_MARKER_DESC, "asset marker description")
        markers.append(MarkerDescription(mname, mid, (x, y, z), size, params))
    return AssetDescription(name, atype, aid, rbs, tuple(markers))


_DESC_DECODERS: dict[int, Callable[[_Reader, Version], Description]] = {
    DescriptionType.MARKER_SET: _dec_markerset_desc,
    DescriptionType.RIGID_BODY: _dec_rb_desc,
    DescriptionType.SKELETON: _dec_skeleton_desc,
    DescriptionType.FORCE_PLATE: _dec_forceplate_desc,
    DescriptionType.DEVICE: _dec_device_desc,
    DescriptionType.CAMERA: _dec_camera_desc,
    DescriptionType.ASSET: _dec_asset_desc,
}

_DECODERS: dict[int, Callable[[_Reader, Version], Message]] = {
    MessageId.CONNECT: _dec_connect,
    MessageId.SERVERINFO: _dec_serverinfo,
    MessageId.REQUEST: _dec_request,
    MessageId.RESPONSE: _dec_response,
    MessageId.REQUEST_MODELDEF: _dec_empty(RequestModelDef),
    MessageId.MODELDEF: _dec_modeldef,
    MessageId.REQUEST_FRAMEOFDATA: _dec_empty(RequestFrameOfData),
    MessageId.FRAMEOFDATA: _dec_frame,
    MessageId.MESSAGESTRING: _dec_messagestring,
    MessageId.DISCONNECT: _dec_empty(Disconnect),
    MessageId.KEEPALIVE: _dec_empty(KeepAlive),
    MessageId.ECHOREQUEST: _dec_echorequest,
    MessageId.ECHORESPONSE: _dec_echoresponse,
    MessageId.DISCOVERY: _dec_discovery,
    MessageId.UNRECOGNIZED_REQUEST: lambda r, v: UnrecognizedRequest(_rest(r)),
}


# --------------------------------------------------------------------------- encode


def encode(msg: Message, version: Version = (4, 1)) -> bytes:
    """One message → its datagram; raises NatNetError if it cannot be represented."""
    if type(version) is not tuple:
        version = tuple(version)  # type: ignore[assignment]
    entry = _ENCODERS.get(type(msg))
    if entry is None:
        raise NatNetError(f"cannot encode {type(msg).__name__}: not a NatNet message")
    msg_id, enc = entry
    try:
        payload = enc(msg, version)
    except struct.error as exc:
        raise NatNetError(f"cannot encode {type(msg).__name__}: {exc}") from None
    if len(payload) > MAX_PAYLOAD:
        raise NatNetError(
            f"{type(msg).__name__} payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}"
        )
    return _HEADER.pack(msg_id, len(payload)) + payload


def _cstr(s: str, what: str) -> bytes:
    b = s.encode("utf-8")
    if b"\0" in b:
        raise NatNetError(f"{what} {s!r} contains a NUL character")
    return b + b"\0"


def _pack_sender(s: Sender) -> bytes:
    name = _cstr(s.app_name, "application name") + s.name_padding
    if len(name) > SENDER_NAME_BYTES:
        raise NatNetError(f"application name {s.app_name!r} is longer than 255 bytes")
    return name.ljust(SENDER_NAME_BYTES, b"\0") + bytes(s.app_version) + bytes(s.natnet_version)


def _enc_serverinfo(m: ServerInfo, version: Version) -> bytes:
    head = _pack_sender(Sender(m.app_name, m.app_version, m.natnet_version, m.name_padding))
    legacy = (m.data_port, m.clock_frequency_hz, m.multicast, m.extra, m.multicast_group)
    if legacy == (0, 0, False, b"", "0.0.0.0"):  # a pre-3.0 server: sender block only
        return head
    try:
        group = [int(x) for x in m.multicast_group.split(".")]
        if len(group) != 4:
            raise ValueError
    except ValueError:
        raise NatNetError(f"multicast group {m.multicast_group!r} is not an IPv4 address") from None
    tail = _SERVER_TAIL.pack(m.clock_frequency_hz, m.data_port, m.multicast, *group)
    return head + tail + m.extra


def _enc_frame(m: FrameOfData, version: Version) -> bytes:
    check_version(version)
    sized = _sized(version)
    out = [_I32.pack(m.frame_number)]

    def section(n: int, body: bytes) -> None:
        out.append(_I32.pack(n))
        if sized:
            out.append(_I32.pack(len(body)))
        out.append(body)

    section(
        len(m.marker_sets),
        b"".join(
            _cstr(ms.name, "marker set name")
            + _I32.pack(len(ms.markers))
            + b"".join(_VEC3.pack(*p) for p in ms.markers)
            for ms in m.marker_sets
        ),
    )
    section(len(m.legacy_markers), b"".join(_VEC3.pack(*p) for p in m.legacy_markers))
    section(len(m.rigid_bodies), _pack_rbs(m.rigid_bodies))
    section(
        len(m.skeletons),
        b"".join(
            _I32x2.pack(s.id, len(s.rigid_bodies)) + _pack_rbs(s.rigid_bodies) for s in m.skeletons
        ),
    )
    if sized:
        section(
            len(m.assets),
            b"".join(
                _I32x2.pack(a.id, len(a.rigid_bodies))
                + _pack_rbs(a.rigid_bodies)
                + _I32.pack(len(a.markers))
                + _pack_lms(a.markers)
                for a in m.assets
            ),
        )
    elif m.assets:
        raise NatNetError(f"NatNet {version[0]}.{version[1]} frames cannot carry assets (4.1+)")
    section(len(m.labeled_markers), _pack_lms(m.labeled_markers))
    section(len(m.force_plates), _pack_analog(m.force_plates))
    section(len(m.devices), _pack_analog(m.devices))
    stamps = (m.timecode, m.timecode_sub, m.timestamp, m.stamp_mid_exposure)
    stamps += (m.stamp_data_received, m.stamp_transmit)
    if sized:
        out.append(
            _SUFFIX41.pack(*stamps, m.precision_timestamp_s, m.precision_timestamp_frac, m.params)
        )
    else:
        out.append(_SUFFIX3.pack(*stamps, m.params))
    out.append(_I32.pack(0))
    return b"".join(out)


def _pack_rbs(rbs: tuple[RigidBody, ...]) -> bytes:
    return b"".join(_RB.pack(*rb) for rb in rbs)


def _pack_lms(lms: tuple[LabeledMarker, ...]) -> bytes:
    return b"".join(_LM.pack(*lm) for lm in lms)


def _pack_analog(devs: tuple[AnalogDevice, ...]) -> bytes:
    out = []
    for d in devs:
        out.append(_I32x2.pack(d.id, len(d.channels)))
        for ch in d.channels:
            out.append(_I32.pack(len(ch)) + struct.pack(f"<{len(ch)}f", *ch))
    return b"".join(out)


def _enc_modeldef(m: ModelDef, version: Version) -> bytes:
    check_version(version)
    sized = _sized(version)
    out = [_I32.pack(len(m.descriptions))]
    for d in m.descriptions:
        if isinstance(d, UnknownDescription):
            if not sized:
                raise NatNetError("unknown descriptions can only be encoded in NatNet 4.1+")
            type_id, body = d.type_id, d.data
        else:
            type_id, enc = _DESC_ENCODERS[type(d)]
            body = enc(d, version)
        out.append(_I32.pack(type_id))
        if sized:
            out.append(_I32.pack(len(body)))
        out.append(body)
    return b"".join(out)


def _names(names: tuple[str, ...], what: str) -> bytes:
    return _I32.pack(len(names)) + b"".join(_cstr(n, what) for n in names)


def _enc_markerset_desc(d: MarkerSetDescription, version: Version) -> bytes:
    return _cstr(d.name, "marker set name") + _names(d.marker_names, "marker name")


def _enc_rb_desc(d: RigidBodyDescription, version: Version) -> bytes:
    out = [_cstr(d.name, "rigid body name"), _RBDESC_HEAD.pack(d.id, d.parent_id, *d.offset)]
    if version >= (4, 2):
        out.append(_QUAT.pack(*d.rotation))
    out.append(_I32.pack(len(d.markers)))
    out.extend(_VEC3.pack(*mk.position) for mk in d.markers)
    out.extend(_I32.pack(mk.active_label) for mk in d.markers)
    if version >= (4, 0):
        out.extend(_cstr(mk.name, "rigid body marker name") for mk in d.markers)
    return b"".join(out)


def _enc_skeleton_desc(d: SkeletonDescription, version: Version) -> bytes:
    return (
        _cstr(d.name, "skeleton name")
        + _I32x2.pack(d.id, len(d.rigid_bodies))
        + b"".join(_enc_rb_desc(b, version) for b in d.rigid_bodies)
    )


def _enc_forceplate_desc(d: ForcePlateDescription, version: Version) -> bytes:
    if len(d.calibration) != 144 or len(d.corners) != 12:
        raise NatNetError("force plate needs 144 calibration values and 12 corner values")
    return (
        _I32.pack(d.id)
        + _cstr(d.serial, "force plate serial")
        + struct.pack("<161f", d.width, d.length, *d.origin, *d.calibration, *d.corners)
        + _I32x2.pack(d.plate_type, d.channel_data_type)
        + _names(d.channel_names, "force plate channel name")
    )


def _enc_device_desc(d: DeviceDescription, version: Version) -> bytes:
    return (
        _I32.pack(d.id)
        + _cstr(d.name, "device name")
        + _cstr(d.serial, "device serial")
        + _I32x2.pack(d.device_type, d.channel_data_type)
        + _names(d.channel_names, "device channel name")
    )


def _enc_camera_desc(d: CameraDescription, version: Version) -> bytes:
    return _cstr(d.name, "camera name") + _VEC3.pack(*d.position) + _QUAT.pack(*d.orientation)


def _enc_asset_desc(d: AssetDescription, version: Version) -> bytes:
    out = [_cstr(d.name, "asset name"), _I32x2.pack(d.asset_type, d.id)]
    out.append(_I32.pack(len(d.rigid_bodies)))
    out.extend(_enc_rb_desc(b, version) for b in d.rigid_bodies)
    out.append(_I32.pack(len(d.markers)))
    for mk in d.markers:
        out.append(_cstr(mk.name, "asset marker name"))
        out.append(_MARKER_DESC.pack(mk.id, *mk.position, mk.size, mk.params))
    return b"".join(out)


_DESC_ENCODERS: dict[type, tuple[int, Callable[[Any, Version], bytes]]] = {
    MarkerSetDescription: (DescriptionType.MARKER_SET, _enc_markerset_desc),
    RigidBodyDescription: (DescriptionType.RIGID_BODY, _enc_rb_desc),
    SkeletonDescription: (DescriptionType.SKELETON, _enc_skeleton_desc),
    ForcePlateDescription: (DescriptionType.FORCE_PLATE, _enc_forceplate_desc),
    DeviceDescription: (DescriptionType.DEVICE, _enc_device_desc),
    CameraDescription: (DescriptionType.CAMERA, _enc_camera_desc),
    AssetDescription: (DescriptionType.ASSET, _enc_asset_desc),
}


def _raw(attr: str) -> Callable[[Any, Version], bytes]:
    return lambda m, version: bytes(getattr(m, attr))


def _nothing(m: Any, version: Version) -> bytes:
    return b""


_ENCODERS: dict[type, tuple[int, Callable[[Any, Version], bytes]]] = {
    Connect: (MessageId.CONNECT, _raw("payload")),
    ServerInfo: (MessageId.SERVERINFO, _enc_serverinfo),
    Request: (MessageId.REQUEST, lambda m, v: _ctext(m.command, "request command") + m.trailer),
    Response: (MessageId.RESPONSE, _raw("payload")),
    RequestModelDef: (MessageId.REQUEST_MODELDEF, _nothing),
    ModelDef: (MessageId.MODELDEF, _enc_modeldef),
    RequestFrameOfData: (MessageId.REQUEST_FRAMEOFDATA, _nothing),
    FrameOfData: (MessageId.FRAMEOFDATA, _enc_frame),
    MessageString: (MessageId.MESSAGESTRING, lambda m, v: _ctext(m.text, "message") + m.trailer),
    Disconnect: (MessageId.DISCONNECT, _nothing),
    KeepAlive: (MessageId.KEEPALIVE, _nothing),
    EchoRequest: (MessageId.ECHOREQUEST, lambda m, v: _U64.pack(m.timestamp)),
    EchoResponse: (
        MessageId.ECHORESPONSE,
        lambda m, v: _U64x2.pack(m.request_timestamp, m.server_timestamp),
    ),
    Discovery: (MessageId.DISCOVERY, _raw("payload")),
    UnrecognizedRequest: (MessageId.UNRECOGNIZED_REQUEST, _raw("payload")),
}


def message_id(data: bytes) -> int | None:
    """The message id of a datagram, without decoding it (None if shorter than a header)."""
    return _HEADER.unpack_from(data, 0)[0] if len(data) >= 4 else None


# --------------------------------------------------------------------------- fast path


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
    """Rigid bodies and timing of a FRAMEOFDATA only, for the daemon's hot path.

    From 4.1 every section it does not need is skipped with its byte count in
    O(1). It checks the header length, every bound it reads through and the
    end-of-data tag. After each decode, `stamps` holds the frame's
    (mid-exposure, data-received, transmit) clock ticks for latency.
    """

    __slots__ = ("_sized", "stamps", "version")

    def __init__(self, version: Version = (4, 1)) -> None:
        self.version = check_version(version)
        self._sized = _sized(self.version)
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
        u2 = _I32x2.unpack_from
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
            _new_body(FastBody, (flat[i], flat[i + 1 : i + 4], flat[i + 4 : i + 8], flat[i + 8],
                                 flat[i + 9] & 1 == 1))
            for i in range(0, 10 * count, 10)
        ]  # fmt: skip
        pos += size
        for _ in range(5):  # skeletons, assets, labeled markers, force plates, devices
            c, sz = u2(data, pos)
            if c < 0 or sz < 0:
                raise NatNetError(f"frame section count {c} / size {sz} out of range", pos)
            pos += 8 + sz
        if pos + 54 != n:  # suffix 50 bytes + end tag
            raise NatNetError(f"frame suffix expected 54 bytes, {n - pos} left", pos)
        _tc, _sub, ts, mid, rec, tx, _ps, _pf, params, tag = _SUFFIX41_TAG.unpack_from(data, pos)
        if tag != 0:
            raise NatNetError("end-of-data tag is not 0", n - 4)
        self.stamps = (mid, rec, tx)
        return _new_body(FastFrame, (frame_number, ts, bodies, params))

    def _decode_walk(self, data: bytes, n: int, frame_number: int) -> FastFrame:
        # 3.x/4.0 have no byte counts: walk the sections before and after the rigid bodies.
        r = _Reader(data, 8, n)
        for _ in range(r.count("marker set", 5)):
            z = data.find(b"\0", r.pos, n)
            if z < 0:
                raise r.fail("unterminated marker set name")
            r.pos = z + 1
            r.need(12 * r.count("marker", 12), "marker set markers")
        r.need(12 * r.count("legacy marker", 12), "legacy markers")
        count = r.count("rigid body", 38)
        p = r.need(38 * count, "rigid bodies")
        bodies = [
            FastBody(t[0], t[1:4], t[4:8], t[8], bool(t[9] & 1))
            for t in _RB.iter_unpack(memoryview(data)[p : p + 38 * count])
        ]
        for _ in range(r.count("skeleton", 8)):
            r.need(4, "skeleton id")
            r.need(38 * r.count("skeleton rigid body", 38), "skeleton rigid bodies")
        r.need(26 * r.count("labeled marker", 26), "labeled markers")
        for what in ("force plate", "device"):
            for _ in range(r.count(what, 8)):
                r.need(4, f"{what} id")
                for _ in range(r.count(f"{what} channel", 4)):
                    r.need(4 * r.count(f"{what} channel frame", 4), f"{what} samples")
        if r.pos + _SUFFIX3.size + 4 != n:
            raise r.fail(f"frame suffix expected {_SUFFIX3.size + 4} bytes, {n - r.pos} left")
        _tc, _sub, ts, mid, rec, tx, params = _SUFFIX3.unpack_from(data, r.pos)
        if _I32.unpack_from(data, n - 4)[0] != 0:
            raise NatNetError("end-of-data tag is not 0", n - 4)
        self.stamps = (mid, rec, tx)
        return FastFrame(frame_number, ts, bodies, params)


_FAST_HEAD = struct.Struct("<HHi")
_new_body = tuple.__new__


@functools.lru_cache(maxsize=256)
def _rb_block(n: int) -> struct.Struct:
    """One precompiled struct for n consecutive rigid bodies."""
    return struct.Struct("<" + "iffffffffh" * n)


# --------------------------------------------------------------------------- output


def to_jsonable(obj: Any) -> Any:
    """A message as plain JSON-able data (for `falconryd mocap decode --json`)."""
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        d = {"type": type(obj).__name__} if isinstance(obj, _MESSAGE_TYPES) else {}
        d.update({k: to_jsonable(v) for k, v in obj._asdict().items()})
        for prop in ("tracking_valid", "model_id", "marker_id"):
            if hasattr(obj, prop):
                d[prop] = getattr(obj, prop)
        return d
    if is_dataclass(obj) and not isinstance(obj, type):
        d = {"type": type(obj).__name__} if isinstance(obj, _MESSAGE_TYPES) else {}
        for f in fields(obj):
            d[f.name] = to_jsonable(getattr(obj, f.name))
        return d
    if isinstance(obj, tuple | list):
        return [to_jsonable(x) for x in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


_MESSAGE_TYPES = tuple(_ENCODERS)
