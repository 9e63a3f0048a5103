"""Generated frames, model definitions and small messages survive encode → decode → encode."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from falconryd.mocap import natnet as nn
from tests.natnet_strategies import frames, model_defs, other_messages

VERSIONS = nn.SUPPORTED_VERSIONS
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _round_trip(msg: object, version: nn.Version) -> None:
    data = nn.encode(msg, version)
    back = nn.decode(data, version)
    assert back == msg
    assert nn.encode(back, version) == data


@pytest.mark.parametrize("version", VERSIONS, ids=lambda v: f"{v[0]}.{v[1]}")
@FAST
@given(data=st.data())
def test_frames_round_trip(version: nn.Version, data: st.DataObject) -> None:
    frame = data.draw(frames(version))
    _round_trip(frame, version)
    fast = nn.FastFrameDecoder(version).decode(nn.encode(frame, version))
    assert fast.frame_number == frame.frame_number
    assert fast.params == frame.params
    assert [b.id for b in fast.bodies] == [rb.id for rb in frame.rigid_bodies]
    assert [b.valid for b in fast.bodies] == [rb.tracking_valid for rb in frame.rigid_bodies]


@pytest.mark.parametrize("version", VERSIONS, ids=lambda v: f"{v[0]}.{v[1]}")
@FAST
@given(data=st.data())
def test_model_defs_round_trip(version: nn.Version, data: st.DataObject) -> None:
    _round_trip(data.draw(model_defs(version)), version)


@settings(max_examples=200, deadline=None)
@given(msg=other_messages())
def test_other_messages_round_trip(msg: object) -> None:
    _round_trip(msg, (4, 1))


def test_version_specific_layouts_differ() -> None:
    rb = nn.RigidBodyDescription(
        "b", 1, -1, (0.0, 0.0, 0.0), (nn.RigidBodyMarker((1, 2, 3), 4, "m"),)
    )
    sizes = {v: len(nn.encode(nn.ModelDef((rb,)), v)) for v in VERSIONS}
    assert sizes[(4, 0)] == sizes[(3, 0)] + 2  # marker name "m\0"
    assert sizes[(4, 1)] == sizes[(4, 0)] + 4  # description byte count
    assert sizes[(4, 2)] == sizes[(4, 1)] + 16  # rotation offset
    f = nn.FrameOfData(1, rigid_bodies=(nn.RigidBody(1, 0, 0, 0, 0, 0, 0, 1),))
    assert len(nn.encode(f, (4, 1))) == len(nn.encode(f, (4, 0))) + 7 * 4 + 8 + 8
    # 4.1: 7 byte counts + the asset section (count + size) + the precision timestamp


def test_assets_need_4_1() -> None:
    f = nn.FrameOfData(1, assets=(nn.Asset(1, (), ()),))
    with pytest.raises(nn.NatNetError, match="assets"):
        nn.encode(f, (4, 0))


def test_encode_rejects_bad_values() -> None:
    with pytest.raises(nn.NatNetError, match="NUL"):
        nn.encode(nn.Request("a\0b"))
    with pytest.raises(nn.NatNetError, match="cannot encode"):
        nn.encode(nn.EchoRequest(-1))
    with pytest.raises(nn.NatNetError, match="not a NatNet message"):
        nn.encode("hello")  # type: ignore[arg-type]
    with pytest.raises(nn.NatNetError, match="not supported"):
        nn.encode(nn.FrameOfData(1), (2, 9))


def test_commands() -> None:
    for cmd in ("Bitstream,4.1", "FrameRate", "TimelinePlay"):
        assert nn.decode(nn.encode(nn.Request(cmd))) == nn.Request(cmd)
    assert nn.Response.of_text("Bitstream,4.1").text == "Bitstream,4.1"
    assert nn.Response.of_int(0).value == 0
    c = nn.Connect.make("falconryd", natnet_version=(4, 1, 0, 0))
    assert len(c.payload) == 264
    assert nn.decode(nn.encode(c)).sender.natnet_version == (4, 1, 0, 0)
    for n in (0, 1, 100, 263, 270, 273):  # a server must accept every CONNECT length
        assert nn.decode(nn.encode(nn.Connect(bytes(n)))) == nn.Connect(bytes(n))


@pytest.mark.parametrize("version", VERSIONS, ids=lambda v: f"{v[0]}.{v[1]}")
@FAST
@given(data=st.data())
def test_the_fast_rigid_body_frame_is_encodes(version: nn.Version, data: st.DataObject) -> None:
    """The simulated Motive's one-struct frame: byte for byte what `encode` makes of it."""
    frame = data.draw(frames(version))._replace(
        marker_sets=(), legacy_markers=(), skeletons=(), assets=(), labeled_markers=(),
        force_plates=(), devices=(),
    )  # fmt: skip
    flat = [v for rb in frame.rigid_bodies for v in rb]
    stamps = (frame.timecode, frame.timecode_sub, frame.timestamp, frame.stamp_mid_exposure,
              frame.stamp_data_received, frame.stamp_transmit)  # fmt: skip
    fast = nn.fast.encode_rigid_body_frame(
        version, frame.frame_number, flat, len(frame.rigid_bodies), stamps,
        (frame.precision_timestamp_s, frame.precision_timestamp_frac), frame.params,
    )  # fmt: skip
    assert fast == nn.encode(frame, version)
    with pytest.raises(nn.NatNetError, match="cannot encode"):
        nn.fast.encode_rigid_body_frame(version, 2**31, flat, len(frame.rigid_bodies), stamps)
