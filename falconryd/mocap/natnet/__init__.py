"""Sans-IO NatNet codec (OptiTrack Motive streaming protocol), bitstream versions 3.0 to 4.2.

`decode(data, version)` turns one UDP datagram into a message object and
`encode(msg, version)` turns it back into the exact bytes; `FastFrameDecoder`
reads only the rigid bodies and timing of a frame (the Station's one frame
decoder). Only FRAMEOFDATA and MODELDEF depend on the bitstream version.

Layout (little endian) from the NatNet SDK's `PacketClient.cpp` and
`NatNetTypes.h`: header `u16 message id, u16 payload bytes`. Frames hold, in
order, marker sets, legacy "other" markers, rigid bodies (38 B each),
skeletons, assets (4.1+), labeled markers (26 B each), force plates, devices,
then the suffix (timecode, timestamp, three camera clock stamps, 4.1+
precision timestamp, params, end tag). From 4.1 each section count is
followed by the section's byte count.

The package, bottom up:

* `wire` — structs, the bounds-checked `Reader`, C strings, `NatNetError`;
* `messages` — ids, versions, the records and messages (and the sender block);
* `sections` — the frame's section table, which both frame decoders walk;
* `decode` — the full decode (every message, every field);
* `fast` — `FastFrameDecoder` (rigid bodies and timing only);
* `encode` — the exact bytes of a message (the simulated Motive's side).
"""

from falconryd.mocap.natnet.decode import decode
from falconryd.mocap.natnet.encode import encode
from falconryd.mocap.natnet.fast import FastBody, FastFrame, FastFrameDecoder
from falconryd.mocap.natnet.messages import (
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    SUPPORTED_VERSIONS,
    AnalogDevice,
    Asset,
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
    MarkerSet,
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
    Sender,
    ServerInfo,
    Skeleton,
    SkeletonDescription,
    UnknownDescription,
    UnrecognizedRequest,
    Vec3,
    Version,
    Version4,
    check_version,
    message_id,
    parse_version,
)
from falconryd.mocap.natnet.wire import SENDER_BYTES, SENDER_NAME_BYTES, NatNetError

__all__ = [
    "MAX_PAYLOAD",
    "MESSAGE_TYPES",
    "SENDER_BYTES",
    "SENDER_NAME_BYTES",
    "SUPPORTED_VERSIONS",
    "AnalogDevice",
    "Asset",
    "AssetDescription",
    "CameraDescription",
    "Connect",
    "Description",
    "DescriptionType",
    "DeviceDescription",
    "Disconnect",
    "Discovery",
    "EchoRequest",
    "EchoResponse",
    "FastBody",
    "FastFrame",
    "FastFrameDecoder",
    "ForcePlateDescription",
    "FrameOfData",
    "KeepAlive",
    "LabeledMarker",
    "MarkerDescription",
    "MarkerSet",
    "MarkerSetDescription",
    "Message",
    "MessageId",
    "MessageString",
    "ModelDef",
    "NatNetError",
    "Quat4",
    "Request",
    "RequestFrameOfData",
    "RequestModelDef",
    "Response",
    "RigidBody",
    "RigidBodyDescription",
    "RigidBodyMarker",
    "Sender",
    "ServerInfo",
    "Skeleton",
    "SkeletonDescription",
    "UnknownDescription",
    "UnrecognizedRequest",
    "Vec3",
    "Version",
    "Version4",
    "check_version",
    "decode",
    "encode",
    "message_id",
    "parse_version",
]
