"""NatNet's vocabulary: message ids, bitstream versions, the records and messages of a datagram.

Hot repeated records (rigid bodies, markers) and FRAMEOFDATA are NamedTuples
(cheap to build, filled with `struct.iter_unpack`); the rest are frozen
dataclasses. The 264-byte sender block of CONNECT, DISCOVERY and SERVERINFO
is read and written here, since messages build and parse it on demand.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple, get_args

from falconryd.mocap.natnet.wire import (
    F32,
    I32,
    SENDER_BYTES,
    SENDER_NAME_BYTES,
    VERSION,
    NatNetError,
    Reader,
    cstr,
)

Version = tuple[int, int]
Vec3 = tuple[float, float, float]
Quat4 = tuple[float, float, float, float]
Version4 = tuple[int, int, int, int]

SUPPORTED_VERSIONS: tuple[Version, ...] = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))
MAX_PAYLOAD = 0xFFFF  # the header's u16 payload length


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
        return cls(pack_sender(Sender(app_name, app_version, natnet_version)) + options)

    @property
    def sender(self) -> Sender | None:
        """The sender block, when the payload has one and it parses."""
        return try_sender(self.payload)


@dataclass(frozen=True, slots=True)
class Discovery:
    payload: bytes = b""

    @property
    def sender(self) -> Sender | None:
        return try_sender(self.payload)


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
        return cls(cstr(text, "response text"))

    @classmethod
    def of_int(cls, value: int) -> Response:
        return cls(I32.pack(value))

    @property
    def value(self) -> int | None:
        if len(self.payload) != 4:
            return None
        value: int = I32.unpack(self.payload)[0]
        return value

    @property
    def as_float(self) -> float | None:
        """4-byte replies to 'FrameRate' and similar are float32."""
        if len(self.payload) != 4:
            return None
        value: float = F32.unpack(self.payload)[0]
        return value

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


MESSAGE_TYPES: tuple[type, ...] = get_args(Message)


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


def is_sized(version: Version) -> bool:
    """4.1+: section and description byte counts, assets, precision timestamp."""
    return version >= (4, 1)


# --------------------------------------------------------------------------- reader


def message_id(data: bytes) -> int | None:
    """The message id of a datagram, without decoding it (None if shorter than a header)."""
    return int.from_bytes(data[:2], "little") if len(data) >= 4 else None


# --------------------------------------------------------------------------- the sender block


def pack_sender(s: Sender) -> bytes:
    name = cstr(s.app_name, "application name") + s.name_padding
    if len(name) > SENDER_NAME_BYTES:
        raise NatNetError(f"application name {s.app_name!r} is longer than 255 bytes")
    return name.ljust(SENDER_NAME_BYTES, b"\0") + bytes(s.app_version) + bytes(s.natnet_version)


def read_sender(r: Reader) -> Sender:
    p = r.need(SENDER_NAME_BYTES, "sender name")
    field_ = r.buf[p : p + SENDER_NAME_BYTES]
    z = field_.find(b"\0")
    if z < 0:
        raise NatNetError("sender name has no NUL within its 256 bytes", p)
    try:
        name = field_[:z].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise NatNetError(f"sender name is not UTF-8 ({exc.reason})", p + exc.start) from None
    a1, a2, a3, a4 = r.unpack(VERSION, "application version")
    n1, n2, n3, n4 = r.unpack(VERSION, "NatNet version")
    return Sender(name, (a1, a2, a3, a4), (n1, n2, n3, n4), field_[z + 1 :].rstrip(b"\0"))


def try_sender(payload: bytes) -> Sender | None:
    if len(payload) < SENDER_BYTES:
        return None
    try:
        return read_sender(Reader(payload, 0, len(payload)))
    except NatNetError:
        return None
