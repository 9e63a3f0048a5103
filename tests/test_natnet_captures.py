"""The codec against real Motive 2.1 (NatNet 3.0) captures and their documented values."""

from __future__ import annotations

from pathlib import Path

import pytest

from falconryd.mocap import natnet
from falconryd.mocap.natnet import (
    Connect,
    Discovery,
    EchoRequest,
    EchoResponse,
    FastFrameDecoder,
    FrameOfData,
    MarkerSetDescription,
    ModelDef,
    NatNetError,
    RequestModelDef,
    RigidBodyDescription,
    ServerInfo,
)

V3 = (3, 0)
BINS = [
    "connect_packet_v3.bin",
    "discovery_packet_v3.bin",
    "echorequest_packet_v3.bin",
    "echoresponse_packet_v3.bin",
    "mocapframe_packet_occluded_v3.bin",
    "mocapframe_packet_v3.bin",
    "modeldef_packet_v3.bin",
    "requestmodeldef_packet_v3.bin",
    "serverinfo_packet_v3.bin",
]


def _read(test_data: Path, name: str) -> bytes:
    return (test_data / "natnet" / name).read_bytes()


@pytest.mark.parametrize("name", BINS)
def test_every_capture_round_trips_exactly(test_data: Path, name: str) -> None:
    data = _read(test_data, name)
    msg = natnet.decode(data, V3)
    assert natnet.encode(msg, V3) == data


def test_frame_values_from_readme(test_data: Path) -> None:
    f = natnet.decode(_read(test_data, "mocapframe_packet_v3.bin"), V3)
    assert isinstance(f, FrameOfData)
    assert f.frame_number == 162734
    assert f.marker_sets == ()
    assert len(f.rigid_bodies) == 1
    rb = f.rigid_bodies[0]
    assert rb.id == 2
    assert rb.position == pytest.approx((0.1744466, 1.4471314, -0.7343040), abs=1e-7)
    assert rb.orientation == pytest.approx(
        (-0.05459423, 0.5099482, 0.04370357, -0.8573577), abs=1e-7
    )
    assert rb.mean_error == pytest.approx(0.0005152203, rel=1e-6)
    assert rb.tracking_valid
    assert f.skeletons == ()
    assert len(f.labeled_markers) == 6
    first, last = f.labeled_markers[0], f.labeled_markers[-1]
    assert (first.model_id, first.marker_id) == (2, 1)
    assert first.position == pytest.approx((0.1272162, 1.5050275, -0.8858284), abs=1e-7)
    assert first.size == pytest.approx(0.02143982, rel=1e-6)
    assert first.params == 10
    assert first.residual == pytest.approx(0.0002074828, rel=1e-6)
    assert (last.model_id, last.marker_id, last.params) == (0, 50007, 18)
    assert last.unlabeled
    assert f.timestamp == pytest.approx(1356.117, abs=1e-3)
    assert f.stamp_mid_exposure == 1416497730518
    assert f.stamp_data_received == 1416497745808
    assert f.stamp_transmit == 1416497748722
    assert f.params == 0
    assert not f.tracked_models_changed


def test_fast_path_agrees_with_full_decode_on_real_frames(test_data: Path) -> None:
    for name in ("mocapframe_packet_v3.bin", "mocapframe_packet_occluded_v3.bin"):
        data = _read(test_data, name)
        full = natnet.decode(data, V3)
        fast = FastFrameDecoder(V3).decode(data)
        assert fast.frame_number == full.frame_number
        assert fast.timestamp_s == full.timestamp
        assert fast.params == full.params
        assert [(b.id, b.position, b.orientation, b.mean_error, b.valid) for b in fast.bodies] == [
            (r.id, r.position, r.orientation, r.mean_error, r.tracking_valid)
            for r in full.rigid_bodies
        ]


def test_occluded_frame_has_marker_sets(test_data: Path) -> None:
    f = natnet.decode(_read(test_data, "mocapframe_packet_occluded_v3.bin"), V3)
    assert [m.name for m in f.marker_sets] == ["FakeTree", "all"]
    assert all(len(m.markers) == 5 for m in f.marker_sets)
    assert f.rigid_bodies[0].id == 7


def test_server_info(test_data: Path) -> None:
    s = natnet.decode(_read(test_data, "serverinfo_packet_v3.bin"), V3)
    assert isinstance(s, ServerInfo)
    assert s.app_name == "Motive"
    assert s.app_version == (2, 1, 0, 0)
    assert s.natnet_version == (3, 0, 0, 0)
    assert s.data_port == 1511
    assert s.multicast
    assert s.multicast_group == "239.255.42.99"
    assert s.clock_frequency_hz == 3312787


def test_model_def(test_data: Path) -> None:
    m = natnet.decode(_read(test_data, "modeldef_packet_v3.bin"), V3)
    assert isinstance(m, ModelDef)
    rb, ms, all_ = m.descriptions
    assert isinstance(rb, RigidBodyDescription)
    assert (rb.name, rb.id, rb.parent_id, len(rb.markers)) == ("RaceQuad", 2, -1, 5)
    assert isinstance(ms, MarkerSetDescription)
    assert ms.marker_names == tuple(f"Marker{i}" for i in range(1, 6))
    assert all_.name == "all"
    assert m.rigid_bodies() == {"RaceQuad": 2}


def test_small_messages(test_data: Path) -> None:
    c = natnet.decode(_read(test_data, "connect_packet_v3.bin"), V3)
    assert isinstance(c, Connect)
    assert c.sender is not None
    assert c.sender.app_name == "NatNetLib"
    assert c.sender.natnet_version == (3, 0, 0, 0)
    assert isinstance(natnet.decode(_read(test_data, "discovery_packet_v3.bin"), V3), Discovery)
    assert natnet.decode(_read(test_data, "echorequest_packet_v3.bin"), V3) == EchoRequest(
        278554190
    )
    e = natnet.decode(_read(test_data, "echoresponse_packet_v3.bin"), V3)
    assert isinstance(e, EchoResponse)
    assert e.request_timestamp == 278554190
    assert natnet.decode(_read(test_data, "requestmodeldef_packet_v3.bin"), V3) == (
        RequestModelDef()
    )


def test_header_length_is_checked(test_data: Path) -> None:
    data = _read(test_data, "mocapframe_packet_v3.bin")
    with pytest.raises(NatNetError, match="header says"):
        natnet.decode(data[:-1], V3)
    with pytest.raises(NatNetError, match="header says"):
        FastFrameDecoder(V3).decode(data + b"\0")


def test_end_tag_is_checked(test_data: Path) -> None:
    data = bytearray(_read(test_data, "mocapframe_packet_v3.bin"))
    data[-1] = 7
    with pytest.raises(NatNetError, match="end-of-data tag"):
        natnet.decode(bytes(data), V3)
    with pytest.raises(NatNetError, match="end-of-data tag"):
        FastFrameDecoder(V3).decode(bytes(data))


def test_forged_count_named_with_offset(test_data: Path) -> None:
    data = bytearray(_read(test_data, "mocapframe_packet_v3.bin"))
    data[12:16] = (10**6).to_bytes(4, "little")  # legacy marker count
    with pytest.raises(NatNetError, match=r"legacy marker count 1000000 .*at byte 12"):
        natnet.decode(bytes(data), V3)
