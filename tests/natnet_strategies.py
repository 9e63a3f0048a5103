"""Hypothesis strategies for NatNet messages of a given bitstream version (shared by the tests)."""

from __future__ import annotations

import math
import struct

from hypothesis import strategies as st

from falconryd.mocap import natnet as nn


def _f32s(n: int) -> st.SearchStrategy[tuple[float, ...]]:
    """n float32 values from raw bits (fast to draw; covers every class of float but NaN)."""
    fmt = struct.Struct(f"<{n}f")
    return st.binary(min_size=4 * n, max_size=4 * n).map(
        lambda b: tuple(0.0 if math.isnan(x) else x for x in fmt.unpack(b))
    )


f32 = st.one_of(st.floats(width=32, allow_nan=False), _f32s(1).map(lambda t: t[0]))
i32 = st.integers(-(2**31), 2**31 - 1)
i16 = st.integers(-(2**15), 2**15 - 1)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
u8x4 = st.tuples(*[st.integers(0, 255)] * 4)
name = st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\0"), max_size=10
)
vec3 = st.tuples(f32, f32, f32)
quat = st.tuples(f32, f32, f32, f32)

rigid_body = st.builds(lambda i, f, p: nn.RigidBody(i, *f, p), i32, _f32s(8), i16)
labeled_marker = st.builds(
    lambda i, f, p, r: nn.LabeledMarker(i, *f, p, r), i32, _f32s(4), i16, f32
)
analog = st.builds(
    nn.AnalogDevice, i32, st.lists(st.lists(f32, max_size=4).map(tuple), max_size=3).map(tuple)
)


def tuples(s: st.SearchStrategy, n: int = 4) -> st.SearchStrategy:
    return st.lists(s, max_size=n).map(tuple)


def frames(version: nn.Version) -> st.SearchStrategy[nn.FrameOfData]:
    sized = version >= (4, 1)
    assets = (
        tuples(st.builds(nn.Asset, i32, tuples(rigid_body, 2), tuples(labeled_marker, 3)), 2)
        if sized
        else st.just(())
    )
    return st.builds(
        nn.FrameOfData,
        frame_number=i32,
        marker_sets=tuples(st.builds(nn.MarkerSet, name, tuples(vec3, 3)), 2),
        legacy_markers=tuples(vec3),
        rigid_bodies=tuples(rigid_body, 5),
        skeletons=tuples(st.builds(nn.Skeleton, i32, tuples(rigid_body, 2)), 2),
        assets=assets,
        labeled_markers=tuples(labeled_marker, 6),
        force_plates=tuples(analog, 2),
        devices=tuples(analog, 2),
        timecode=u32,
        timecode_sub=u32,
        timestamp=st.floats(allow_nan=False),
        stamp_mid_exposure=u64,
        stamp_data_received=u64,
        stamp_transmit=u64,
        precision_timestamp_s=u32 if sized else st.just(0),
        precision_timestamp_frac=u32 if sized else st.just(0),
        params=i16,
    )


def rb_descriptions(version: nn.Version) -> st.SearchStrategy[nn.RigidBodyDescription]:
    marker_name = name if version >= (4, 0) else st.just("")
    rotation = quat if version >= (4, 2) else st.just((0.0, 0.0, 0.0, 1.0))
    return st.builds(
        nn.RigidBodyDescription,
        name,
        i32,
        i32,
        vec3,
        tuples(st.builds(nn.RigidBodyMarker, vec3, i32, marker_name), 3),
        rotation,
    )


def descriptions(version: nn.Version) -> st.SearchStrategy:
    rb = rb_descriptions(version)
    options = [
        st.builds(nn.MarkerSetDescription, name, tuples(name)),
        rb,
        st.builds(nn.SkeletonDescription, name, i32, tuples(rb, 2)),
        st.builds(
            nn.ForcePlateDescription,
            i32,
            name,
            f32,
            f32,
            vec3,
            _f32s(144),
            _f32s(12),
            i32,
            i32,
            tuples(name, 3),
        ),
        st.builds(nn.DeviceDescription, i32, name, name, i32, i32, tuples(name, 3)),
        st.builds(nn.CameraDescription, name, vec3, quat),
        st.builds(
            nn.AssetDescription,
            name,
            i32,
            i32,
            tuples(rb, 2),
            tuples(st.builds(nn.MarkerDescription, name, i32, vec3, f32, i16), 3),
        ),
    ]
    if version >= (4, 1):
        options.append(
            st.builds(nn.UnknownDescription, st.integers(7, 1000), st.binary(max_size=20))
        )
    return st.one_of(options)


def model_defs(version: nn.Version) -> st.SearchStrategy[nn.ModelDef]:
    return st.builds(nn.ModelDef, tuples(descriptions(version), 5))


def other_messages() -> st.SearchStrategy:
    return st.one_of(
        st.builds(nn.Connect, st.binary(max_size=273)),
        st.builds(
            nn.ServerInfo,
            name,
            u8x4,
            u8x4,
            u64,
            st.integers(1, 65535),
            st.booleans(),
            u8x4.map(lambda t: ".".join(map(str, t))),
        ),
        st.builds(nn.Request, name),
        st.builds(nn.Response, st.binary(max_size=40)),
        st.builds(nn.MessageString, name),
        st.builds(nn.EchoRequest, u64),
        st.builds(nn.EchoResponse, u64, u64),
        st.just(nn.RequestModelDef()),
        st.just(nn.KeepAlive()),
        st.just(nn.Disconnect()),
        st.just(nn.RequestFrameOfData()),
        st.builds(nn.Discovery, st.binary(max_size=300)),
    )
