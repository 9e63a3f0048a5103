"""Full decode: one datagram → one message, every field, every bound checked.

Decoding is total and bounded: any byte string gives a message or a
`NatNetError` naming what is wrong and the byte offset in the datagram.
Every count is checked against the bytes left (times the smallest possible
item size) before anything is allocated, the header's payload length must
match the datagram, 4.1+ section byte counts must match their content, and a
frame must end with the zero end-of-data tag. FRAMEOFDATA walks the section
table of `sections.py` (the fast decode walks the same one).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from itertools import repeat
from typing import Any, cast

from falconryd.mocap.natnet.messages import (
    SUPPORTED_VERSIONS,
    AssetDescription,
    CameraDescription,
    Connect,
    Description,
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
    MarkerDescription,
    MarkerSetDescription,
    Message,
    MessageId,
    MessageString,
    ModelDef,
    Quat4,
    Request,
    RequestFrameOfData,
    RequestModelDef,
    Response,
    RigidBody,
    RigidBodyDescription,
    RigidBodyMarker,
    ServerInfo,
    SkeletonDescription,
    UnknownDescription,
    UnrecognizedRequest,
    Version,
    check_version,
    is_sized,
    read_sender,
)
from falconryd.mocap.natnet.sections import SECTIONS, read_sized
from falconryd.mocap.natnet.wire import (
    HEADER,
    I32,
    LM,
    MARKER_DESC,
    QUAT,
    RB,
    RBDESC_HEAD,
    SERVER_TAIL,
    SUFFIX3_TAG,
    SUFFIX41_TAG,
    U64,
    VEC3,
    I32x2,
    NatNetError,
    Reader,
    U64x2,
    tuple_new,
)


def decode(data: bytes, version: Version = (4, 1)) -> Message:
    """One datagram → one message; raises NatNetError (only) on anything malformed."""
    if type(data) is not bytes:
        if not isinstance(data, bytearray | memoryview):
            raise NatNetError(f"expected bytes, got {type(data).__name__}")
        data = bytes(data)
    n = len(data)
    if n < 4:
        raise NatNetError(f"datagram of {n} bytes is shorter than the 4-byte header", 0)
    msg_id, n_bytes = HEADER.unpack_from(data, 0)
    if n_bytes != n - 4:
        raise NatNetError(f"header says {n_bytes} payload bytes, datagram has {n - 4}", 2)
    if type(version) is not tuple:
        version = cast(Version, tuple(version))  # a list (from a config file): that version
    if msg_id == 7 and version >= (4, 1) and version in _OK_VERSIONS:
        msg: Message
        msg, pos = _dec_frame_sized(data, n)  # the hot path, without a Reader
    else:
        handler = _DECODERS.get(msg_id)
        if handler is None:
            raise NatNetError(f"unknown message id {msg_id}", 0)
        r = Reader(data, 4, n)
        msg = handler(r, version)
        pos = r.pos
    if pos != n:
        name = MessageId(msg_id).name
        raise NatNetError(f"{n - pos} unexpected bytes after the {name} content", pos)
    return msg


def _dec_empty(cls: Callable[[], Message]) -> Callable[[Reader, Version], Message]:
    def dec(r: Reader, version: Version) -> Message:
        return cls()

    return dec


def _dec_text(r: Reader, what: str) -> tuple[str, bytes]:
    # Commands and messages are free text; NatNetLib sends binary bytes in some
    # ("service20,-1,\r\x08..."), so undecodable bytes survive as surrogates.
    p = r.pos
    z = r.buf.find(b"\0", p, r.end)
    if z < 0:
        raise r.fail(f"unterminated {what} string")
    text = r.buf[p:z].decode("utf-8", "surrogateescape")
    r.pos = z + 1
    return text, r.rest()


def _dec_serverinfo(r: Reader, version: Version) -> ServerInfo:
    s = read_sender(r)
    if r.pos == r.end:  # NatNet < 3 servers stop here
        return ServerInfo(s.app_name, s.app_version, s.natnet_version, 0, 0, False, "0.0.0.0",
                          s.name_padding, b"")  # fmt: skip
    clock, port, mcast, a, b, c, d = r.unpack(SERVER_TAIL, "server connection info")
    extra = r.buf[r.pos : r.end]
    r.pos = r.end
    return ServerInfo(s.app_name, s.app_version, s.natnet_version, clock, port, mcast,
                      f"{a}.{b}.{c}.{d}", s.name_padding, extra)  # fmt: skip


def _dec_connect(r: Reader, version: Version) -> Connect:
    payload = r.buf[r.pos : r.end]
    r.pos = r.end
    return Connect(payload)


def _dec_discovery(r: Reader, version: Version) -> Discovery:
    payload = r.buf[r.pos : r.end]
    r.pos = r.end
    return Discovery(payload)


def _dec_request(r: Reader, version: Version) -> Request:
    return Request(*_dec_text(r, "request command"))


def _dec_response(r: Reader, version: Version) -> Response:
    payload = r.buf[r.pos : r.end]
    r.pos = r.end
    return Response(payload)


def _dec_messagestring(r: Reader, version: Version) -> MessageString:
    return MessageString(*_dec_text(r, "message"))


def _dec_echorequest(r: Reader, version: Version) -> EchoRequest:
    return EchoRequest(r.unpack(U64, "echo timestamp")[0])


def _dec_echoresponse(r: Reader, version: Version) -> EchoResponse:
    return EchoResponse(*r.unpack(U64x2, "echo timestamps"))


# ---- FRAMEOFDATA


_OK_VERSIONS = frozenset(SUPPORTED_VERSIONS)


def _dec_frame(r: Reader, version: Version) -> FrameOfData:
    # Flat loops with the bounds checks inline: this runs for every frame at up to 360 Hz.
    if version not in _OK_VERSIONS:
        check_version(version)
    if version >= (4, 1):
        frame, r.pos = _dec_frame_sized(r.buf, r.end)
        return frame
    buf, end, mv = r.buf, r.end, r.mv
    i32 = I32.unpack_from
    pos = r.pos
    if pos + 4 > end:
        r.need(4, "frame number")
    vals: list[Any] = [i32(buf, pos)[0]]
    pos += 4
    for what, item_min, st, make, items, _skip, since_41 in SECTIONS:
        if since_41:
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
            raise r.bad_count(what, n, item_min, at)
        if not n:
            vals.append(())
        elif st is not None:
            k = st.size * n
            it = st.iter_unpack(mv[pos : pos + k])
            vals.append(tuple(it) if make is None else tuple(map(tuple_new, repeat(make), it)))
            pos += k
        else:
            assert items is not None
            r.pos = pos
            vals.append(items(r, n))
            pos = r.pos
    return _frame_suffix(r, pos, vals, SUFFIX3_TAG)


def _dec_frame_sized(buf: bytes, end: int) -> tuple[FrameOfData, int]:
    """4.1+: every section is (count, byte count, items); the byte count bounds the items.

    Works on the datagram directly (a Reader only for variable-size sections and errors);
    returns the frame and the offset after it. Pairs of empty sections — the usual marker
    sets + legacy markers, skeletons + assets, force plates + devices — are one comparison.
    """
    if end < 8:
        raise NatNetError(f"truncated frame number: need 4 bytes, {end - 4} left", 4)
    mv = memoryview(buf)
    frame_number = I32.unpack_from(buf, 4)[0]
    if buf.startswith(_ZERO16, 8):
        head: list[Any] = [(), ()]
        pos = 24
    else:
        head, pos = read_sized(buf, 8, end, mv, SECTIONS[0:2])
    # rigid bodies: fixed 38-byte records, inline (the section the daemon lives on)
    if pos + 8 > end:
        raise NatNetError(f"truncated rigid body section header ({end - pos} bytes left)", pos)
    n, size = I32x2.unpack_from(buf, pos)
    if n < 0 or size != 38 * n or size > end - pos - 8:
        read_sized(buf, pos, end, mv, SECTIONS[2:3])  # raises the precise error
        raise NatNetError(f"rigid body section count {n} / size {size} inconsistent", pos)
    pos += 8
    rbs = tuple(map(tuple_new, repeat(RigidBody), RB.iter_unpack(mv[pos : pos + size])))
    pos += size
    if buf.startswith(_ZERO16, pos):
        mid: list[Any] = [(), ()]
        pos += 16
    else:
        mid, pos = read_sized(buf, pos, end, mv, SECTIONS[3:5])
    # labeled markers: fixed 26-byte records, inline
    if pos + 8 > end:
        raise NatNetError(f"truncated labeled marker section header ({end - pos} bytes left)", pos)
    n, size = I32x2.unpack_from(buf, pos)
    if n < 0 or size != 26 * n or size > end - pos - 8:
        read_sized(buf, pos, end, mv, SECTIONS[5:6])  # raises the precise error
        raise NatNetError(f"labeled marker section count {n} / size {size} inconsistent", pos)
    pos += 8
    lms = tuple(map(tuple_new, repeat(LabeledMarker), LM.iter_unpack(mv[pos : pos + size])))
    pos += size
    if buf.startswith(_ZERO16, pos):
        tail: list[Any] = [(), ()]
        pos += 16
    else:
        tail, pos = read_sized(buf, pos, end, mv, SECTIONS[6:8])
    if pos + 54 > end:
        raise NatNetError(f"truncated frame suffix: need 54 bytes, {end - pos} left", pos)
    t = SUFFIX41_TAG.unpack_from(buf, pos)
    pos += 54
    if t[-1] != 0:
        raise NatNetError(f"end-of-data tag is {t[-1]}, expected 0", pos - 4)
    vals = (frame_number, *head, rbs, *mid, lms, *tail, *t[:-1])
    return tuple_new(FrameOfData, vals), pos


_ZERO16 = bytes(16)


def _frame_suffix(r: Reader, pos: int, vals: list[Any], st: struct.Struct) -> FrameOfData:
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
    return tuple_new(FrameOfData, vals)


# ---- MODELDEF


def _dec_modeldef(r: Reader, version: Version) -> ModelDef:
    check_version(version)
    sized = is_sized(version)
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


def _dec_markerset_desc(r: Reader, version: Version) -> MarkerSetDescription:
    name = r.string("marker set name")
    n = r.count("marker name", 1)
    return MarkerSetDescription(name, tuple(r.string("marker name") for _ in range(n)))


def _dec_rb_desc(r: Reader, version: Version) -> RigidBodyDescription:
    name = r.string("rigid body name")
    rid, parent, ox, oy, oz = r.unpack(RBDESC_HEAD, "rigid body description")
    rotation: Quat4 = (0.0, 0.0, 0.0, 1.0)
    if version >= (4, 2):
        rotation = r.unpack(QUAT, "rigid body rotation offset")
    named = version >= (4, 0)
    n = r.count("rigid body marker", 16 + (1 if named else 0))
    positions = r.records(VEC3, n, None, "rigid body marker offsets")
    p = r.need(4 * n, "rigid body marker labels")
    labels = struct.unpack_from(f"<{n}i", r.buf, p) if n else ()
    names = tuple(r.string("rigid body marker name") for _ in range(n)) if named else ("",) * n
    markers = tuple(RigidBodyMarker(positions[i], labels[i], names[i]) for i in range(n))
    return RigidBodyDescription(name, rid, parent, (ox, oy, oz), markers, rotation)


def _dec_skeleton_desc(r: Reader, version: Version) -> SkeletonDescription:
    name = r.string("skeleton name")
    sid = r.i32("skeleton id")
    n = r.count("skeleton bone", 25)
    return SkeletonDescription(name, sid, tuple(_dec_rb_desc(r, version) for _ in range(n)))


def _dec_forceplate_desc(r: Reader, version: Version) -> ForcePlateDescription:
    fid = r.i32("force plate id")
    serial = r.string("force plate serial")
    p = r.need(4 * (2 + 3 + 144 + 12), "force plate geometry")
    vals = struct.unpack_from("<161f", r.buf, p)
    plate_type, data_type = r.unpack(I32x2, "force plate types")
    n = r.count("force plate channel name", 1)
    names = tuple(r.string("force plate channel name") for _ in range(n))
    return ForcePlateDescription(
        fid, serial, vals[0], vals[1], vals[2:5], vals[5:149], vals[149:161],
        plate_type, data_type, names,
    )  # fmt: skip


def _dec_device_desc(r: Reader, version: Version) -> DeviceDescription:
    did = r.i32("device id")
    name = r.string("device name")
    serial = r.string("device serial")
    dtype, ctype = r.unpack(I32x2, "device types")
    n = r.count("device channel name", 1)
    names = tuple(r.string("device channel name") for _ in range(n))
    return DeviceDescription(did, name, serial, dtype, ctype, names)


def _dec_camera_desc(r: Reader, version: Version) -> CameraDescription:
    name = r.string("camera name")
    pos = r.unpack(VEC3, "camera position")
    rot = r.unpack(QUAT, "camera orientation")
    return CameraDescription(name, pos, rot)


def _dec_asset_desc(r: Reader, version: Version) -> AssetDescription:
    name = r.string("asset name")
    atype, aid = r.unpack(I32x2, "asset type and id")
    n = r.count("asset rigid body", 25)
    rbs = tuple(_dec_rb_desc(r, version) for _ in range(n))
    n = r.count("asset marker", 1 + MARKER_DESC.size)
    markers = []
    for _ in range(n):
        mname = r.string("asset marker name")
        mid, x, y, z, size, params = r.unpack(MARKER_DESC, "asset marker description")
        markers.append(MarkerDescription(mname, mid, (x, y, z), size, params))
    return AssetDescription(name, atype, aid, rbs, tuple(markers))


_DESC_DECODERS: dict[int, Callable[[Reader, Version], Description]] = {
    DescriptionType.MARKER_SET: _dec_markerset_desc,
    DescriptionType.RIGID_BODY: _dec_rb_desc,
    DescriptionType.SKELETON: _dec_skeleton_desc,
    DescriptionType.FORCE_PLATE: _dec_forceplate_desc,
    DescriptionType.DEVICE: _dec_device_desc,
    DescriptionType.CAMERA: _dec_camera_desc,
    DescriptionType.ASSET: _dec_asset_desc,
}

_DECODERS: dict[int, Callable[[Reader, Version], Message]] = {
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
    MessageId.UNRECOGNIZED_REQUEST: lambda r, v: UnrecognizedRequest(r.rest()),
}
