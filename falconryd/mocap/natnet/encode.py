"""Encode: one message → its exact datagram (what the simulated Motive sends).

`encode(decode(data, v), v) == data` for every datagram the codec accepts,
including Motive's quirks kept as bytes (name padding, trailers).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, cast

from falconryd.mocap.natnet.messages import (
    MAX_PAYLOAD,
    AnalogDevice,
    AssetDescription,
    CameraDescription,
    Connect,
    DescriptionType,
    DeviceDescription,
    Disconnect,
    Discovery,
    EchoRequest,
    EchoResponse,
    ForcePlateDescription,
    FrameOfData,
    KeepAlive,
    LabeledMarker,
    MarkerSetDescription,
    Message,
    MessageId,
    MessageString,
    ModelDef,
    Request,
    RequestFrameOfData,
    RequestModelDef,
    Response,
    RigidBody,
    RigidBodyDescription,
    Sender,
    ServerInfo,
    SkeletonDescription,
    UnknownDescription,
    UnrecognizedRequest,
    Version,
    check_version,
    is_sized,
    pack_sender,
)
from falconryd.mocap.natnet.wire import (
    HEADER,
    I32,
    LM,
    MARKER_DESC,
    QUAT,
    RB,
    RBDESC_HEAD,
    SERVER_TAIL,
    SUFFIX3,
    SUFFIX41,
    U64,
    VEC3,
    I32x2,
    NatNetError,
    U64x2,
    cstr,
)


def encode(msg: Message, version: Version = (4, 1)) -> bytes:
    """One message → its datagram; raises NatNetError if it cannot be represented."""
    if type(version) is not tuple:
        version = cast(Version, tuple(version))  # a list (from a config file): that version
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
    return HEADER.pack(msg_id, len(payload)) + payload


def _ctext(s: str, what: str) -> bytes:
    b = s.encode("utf-8", "surrogateescape")
    if b"\0" in b:
        raise NatNetError(f"{what} {s!r} contains a NUL character")
    return b + b"\0"


def _enc_serverinfo(m: ServerInfo, version: Version) -> bytes:
    head = pack_sender(Sender(m.app_name, m.app_version, m.natnet_version, m.name_padding))
    legacy = (m.data_port, m.clock_frequency_hz, m.multicast, m.extra, m.multicast_group)
    if legacy == (0, 0, False, b"", "0.0.0.0"):  # a pre-3.0 server: sender block only
        return head
    try:
        group = [int(x) for x in m.multicast_group.split(".")]
        if len(group) != 4:
            raise ValueError
    except ValueError:
        raise NatNetError(f"multicast group {m.multicast_group!r} is not an IPv4 address") from None
    tail = SERVER_TAIL.pack(m.clock_frequency_hz, m.data_port, m.multicast, *group)
    return head + tail + m.extra


def _enc_frame(m: FrameOfData, version: Version) -> bytes:
    check_version(version)
    sized = is_sized(version)
    out = [I32.pack(m.frame_number)]

    def section(n: int, body: bytes) -> None:
        out.append(I32.pack(n))
        if sized:
            out.append(I32.pack(len(body)))
        out.append(body)

    section(
        len(m.marker_sets),
        b"".join(
            cstr(ms.name, "marker set name")
            + I32.pack(len(ms.markers))
            + b"".join(VEC3.pack(*p) for p in ms.markers)
            for ms in m.marker_sets
        ),
    )
    section(len(m.legacy_markers), b"".join(VEC3.pack(*p) for p in m.legacy_markers))
    section(len(m.rigid_bodies), _pack_rbs(m.rigid_bodies))
    section(
        len(m.skeletons),
        b"".join(
            I32x2.pack(s.id, len(s.rigid_bodies)) + _pack_rbs(s.rigid_bodies) for s in m.skeletons
        ),
    )
    if sized:
        section(
            len(m.assets),
            b"".join(
                I32x2.pack(a.id, len(a.rigid_bodies))
                + _pack_rbs(a.rigid_bodies)
                + I32.pack(len(a.markers))
                + _pack_lms(a.markers)
                for a in m.assets
            ),
        )
    elif m.assets:
        raise NatNetError(f"NatNet {version[0]}.{version[1]} frames cannot carry assets (4.1+)")
    section(len(m.labeled_markers), _pack_lms(m.labeled_markers))
    section(len(m.force_plates), _pack_analog(m.force_plates))
    section(len(m.devices), _pack_analog(m.devices))
    stamps = (m.timecode, m.timecode_sub, m.timestamp, m.stamp_mid_exposure,
              m.stamp_data_received, m.stamp_transmit)  # fmt: skip
    if sized:
        out.append(
            SUFFIX41.pack(*stamps, m.precision_timestamp_s, m.precision_timestamp_frac, m.params)
        )
    else:
        out.append(SUFFIX3.pack(*stamps, m.params))
    out.append(I32.pack(0))
    return b"".join(out)


def _pack_rbs(rbs: tuple[RigidBody, ...]) -> bytes:
    return b"".join(RB.pack(*rb) for rb in rbs)


def _pack_lms(lms: tuple[LabeledMarker, ...]) -> bytes:
    return b"".join(LM.pack(*lm) for lm in lms)


def _pack_analog(devs: tuple[AnalogDevice, ...]) -> bytes:
    out = []
    for d in devs:
        out.append(I32x2.pack(d.id, len(d.channels)))
        for ch in d.channels:
            out.append(I32.pack(len(ch)) + struct.pack(f"<{len(ch)}f", *ch))
    return b"".join(out)


def _enc_modeldef(m: ModelDef, version: Version) -> bytes:
    check_version(version)
    sized = is_sized(version)
    out = [I32.pack(len(m.descriptions))]
    for d in m.descriptions:
        if isinstance(d, UnknownDescription):
            if not sized:
                raise NatNetError("unknown descriptions can only be encoded in NatNet 4.1+")
            type_id, body = d.type_id, d.data
        else:
            type_id, enc = _DESC_ENCODERS[type(d)]
            body = enc(d, version)
        out.append(I32.pack(type_id))
        if sized:
            out.append(I32.pack(len(body)))
        out.append(body)
    return b"".join(out)


def _names(names: tuple[str, ...], what: str) -> bytes:
    return I32.pack(len(names)) + b"".join(cstr(n, what) for n in names)


def _enc_markerset_desc(d: MarkerSetDescription, version: Version) -> bytes:
    return cstr(d.name, "marker set name") + _names(d.marker_names, "marker name")


def _enc_rb_desc(d: RigidBodyDescription, version: Version) -> bytes:
    out = [cstr(d.name, "rigid body name"), RBDESC_HEAD.pack(d.id, d.parent_id, *d.offset)]
    if version >= (4, 2):
        out.append(QUAT.pack(*d.rotation))
    out.append(I32.pack(len(d.markers)))
    out.extend(VEC3.pack(*mk.position) for mk in d.markers)
    out.extend(I32.pack(mk.active_label) for mk in d.markers)
    if version >= (4, 0):
        out.extend(cstr(mk.name, "rigid body marker name") for mk in d.markers)
    return b"".join(out)


def _enc_skeleton_desc(d: SkeletonDescription, version: Version) -> bytes:
    return (
        cstr(d.name, "skeleton name")
        + I32x2.pack(d.id, len(d.rigid_bodies))
        + b"".join(_enc_rb_desc(b, version) for b in d.rigid_bodies)
    )


def _enc_forceplate_desc(d: ForcePlateDescription, version: Version) -> bytes:
    if len(d.calibration) != 144 or len(d.corners) != 12:
        raise NatNetError("force plate needs 144 calibration values and 12 corner values")
    return (
        I32.pack(d.id)
        + cstr(d.serial, "force plate serial")
        + struct.pack("<161f", d.width, d.length, *d.origin, *d.calibration, *d.corners)
        + I32x2.pack(d.plate_type, d.channel_data_type)
        + _names(d.channel_names, "force plate channel name")
    )


def _enc_device_desc(d: DeviceDescription, version: Version) -> bytes:
    return (
        I32.pack(d.id)
        + cstr(d.name, "device name")
        + cstr(d.serial, "device serial")
        + I32x2.pack(d.device_type, d.channel_data_type)
        + _names(d.channel_names, "device channel name")
    )


def _enc_camera_desc(d: CameraDescription, version: Version) -> bytes:
    return cstr(d.name, "camera name") + VEC3.pack(*d.position) + QUAT.pack(*d.orientation)


def _enc_asset_desc(d: AssetDescription, version: Version) -> bytes:
    out = [cstr(d.name, "asset name"), I32x2.pack(d.asset_type, d.id)]
    out.append(I32.pack(len(d.rigid_bodies)))
    out.extend(_enc_rb_desc(b, version) for b in d.rigid_bodies)
    out.append(I32.pack(len(d.markers)))
    for mk in d.markers:
        out.append(cstr(mk.name, "asset marker name"))
        out.append(MARKER_DESC.pack(mk.id, *mk.position, mk.size, mk.params))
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
    EchoRequest: (MessageId.ECHOREQUEST, lambda m, v: U64.pack(m.timestamp)),
    EchoResponse: (
        MessageId.ECHORESPONSE,
        lambda m, v: U64x2.pack(m.request_timestamp, m.server_timestamp),
    ),
    Discovery: (MessageId.DISCOVERY, _raw("payload")),
    UnrecognizedRequest: (MessageId.UNRECOGNIZED_REQUEST, _raw("payload")),
}
