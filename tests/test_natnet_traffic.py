"""A whole real Motive session (traffic.pcapng) against OptiTrack's own SampleClient printout."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from _data import NATNET

from falconryd.mocap import natnet
from falconryd.mocap.natnet import FastFrameDecoder, FrameOfData, ModelDef, ServerInfo
from falconryd.mocap.pcap import PcapError, read_udp

V3 = (3, 0)


def _sample_client(path: Path) -> dict[int, dict]:
    """FrameID → {timestamp, bodies: {id: (x, y, z, qx, qy, qz, qw)}} as SampleClient printed."""
    frames: dict[int, dict] = {}
    cur: dict | None = None
    rb_id: int | None = None
    for line in path.read_text().splitlines():
        if m := re.match(r"FrameID : (\d+)", line):
            cur = frames.setdefault(int(m.group(1)), {"bodies": {}})
        elif cur is None:
            continue
        elif m := re.match(r"Timestamp : ([\d.]+)", line):
            cur["timestamp"] = float(m.group(1))
        elif m := re.match(r"Rigid Body \[ID=(\d+)", line):
            rb_id = int(m.group(1))
        elif line.startswith("\t") and rb_id is not None:
            parts = line.split()
            try:
                cur["bodies"][rb_id] = tuple(float(p) for p in parts)
                rb_id = None
            except ValueError:
                pass  # the "x y z qx ..." header line
    return frames


@pytest.fixture(scope="module")
def session() -> list:
    return list(read_udp(NATNET / "traffic.pcapng"))


def test_every_datagram_decodes_and_round_trips(session: list) -> None:
    kinds: dict[str, int] = {}
    for d in session:
        msg = natnet.decode(d.payload, V3)
        assert natnet.encode(msg, V3) == d.payload
        kinds[type(msg).__name__] = kinds.get(type(msg).__name__, 0) + 1
    assert kinds["FrameOfData"] == 518
    assert kinds["ServerInfo"] == 2
    assert kinds["ModelDef"] == 1


def test_frames_agree_with_sample_client(session: list, test_data: Path) -> None:
    printed = _sample_client(test_data / "natnet" / "SampleClient_output.txt")
    assert len(printed) > 200
    frames = [natnet.decode(d.payload, V3) for d in session if d.dport == 1511]
    frames = [f for f in frames if isinstance(f, FrameOfData)]
    assert len(frames) == 518
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers) and len(set(numbers)) == 518
    by_number = {f.frame_number: f for f in frames}
    assert set(printed) <= set(by_number), "SampleClient printed a frame not in the capture"
    checked = 0
    fast = FastFrameDecoder(V3)
    for number, expect in printed.items():
        f = by_number[number]
        assert f.timestamp == pytest.approx(expect["timestamp"], abs=0.005 + 1e-9)
        assert {rb.id for rb in f.rigid_bodies} == set(expect["bodies"])
        for rb in f.rigid_bodies:
            assert rb.position + rb.orientation == pytest.approx(
                expect["bodies"][rb.id], abs=0.005 + 1e-9
            ), f"frame {number} body {rb.id}"
            checked += 1
        raw = next(d.payload for d in session if d.payload[4:8] == number.to_bytes(4, "little"))
        assert fast.decode(raw).frame_number == number
    assert checked == len(printed)


def test_session_messages(session: list) -> None:
    msgs = [natnet.decode(d.payload, V3) for d in session]
    info = next(m for m in msgs if isinstance(m, ServerInfo))
    assert info.app_version[:2] == (2, 1)
    model = next(m for m in msgs if isinstance(m, ModelDef))
    assert model.rigid_bodies() == {"RaceQuad": 2}
    responses = [m for m in msgs if isinstance(m, natnet.Response)]
    assert any(r.as_float == 120.0 for r in responses)  # FrameRate


def test_pcap_reader_rejects_garbage(tmp_path: Path) -> None:
    p = tmp_path / "x.pcap"
    p.write_bytes(b"not a capture at all")
    with pytest.raises(PcapError, match="not a pcap"):
        list(read_udp(p))
