"""The fake Motive: sans-IO answers through the project's codec, the UDP stream, a real client."""

from __future__ import annotations

import asyncio
import socket
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from falconryd.mocap import natnet
from falconryd.mocap.frames import to_mocap_frame
from falconryd.scene import RigidBodySample
from falconryd.sim.motive import MotiveError, MotiveServer, MotiveSettings, serve_motive

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

ROOT = Path(__file__).resolve().parents[1]
ADDR = ("127.0.0.1", 50000)
Q45 = np.array([0.0, 0.0, 0.38268343, 0.92387953])  # 45° about world z


def samples(t: float = 0.0) -> list[RigidBodySample]:
    return [
        RigidBodySample(1, np.array([1.0, 2.0, 0.5 + 0.1 * t]), np.array([0.0, 0.0, 0.0, 1.0])),
        RigidBodySample(2, np.array([0.3, -0.2, 1.1]), Q45),
        RigidBodySample(3, np.array([0.0, 0.0, 1.3]), Q45, tracking_valid=False),
    ]


def ask(server: MotiveServer, msg, now: float = 1.0):
    replies = server.handle(natnet.encode(msg, server.version), ADDR, now)
    return [natnet.decode(d, server.version) for d, _ in replies]


@pytest.mark.parametrize("length", [0, 1, 4, 100, 264, 273])
def test_connect_of_any_length_gets_serverinfo(length: int) -> None:
    server = MotiveServer(MotiveSettings(version=(4, 2), multicast=False))
    datagram = struct.pack("<HH", 0, length) + bytes(range(length % 256))[:length].ljust(length)
    (reply,) = server.handle(datagram, ADDR, 0.0)
    info = natnet.decode(reply[0], (4, 2))
    assert isinstance(info, natnet.ServerInfo)
    assert info.app_name == "Motive" and info.natnet_version[:2] == (4, 2)
    assert not info.multicast and info.data_port == 1511
    assert ADDR in server.clients


def test_modeldef_echo_and_requests() -> None:
    server = MotiveServer()
    (mdef,) = ask(server, natnet.RequestModelDef())
    assert mdef.rigid_bodies() == {"flapper": 1, "hand": 2, "chest": 3}
    (echo,) = ask(server, natnet.EchoRequest(123456), now=2.5)
    assert echo.request_timestamp == 123456 and echo.server_timestamp == 25_000_000
    (rate,) = ask(server, natnet.Request("FrameRate"))
    assert rate.as_float == pytest.approx(120.0)
    (ok,) = ask(server, natnet.Request("Bitstream,3.1"))
    assert ok.value == 0 and server.version == (3, 1)
    (bad,) = ask(server, natnet.Request("Bitstream,9.9"))
    assert bad.value == 1 and server.version == (3, 1)
    (ack,) = ask(server, natnet.Request("TimelinePlay"))
    assert ack.value == 0
    (unknown,) = ask(server, natnet.Request("TestRequest"))  # as Motive answered it (capture)
    assert isinstance(unknown, natnet.UnrecognizedRequest) and len(unknown.payload) == 264


def test_bad_datagrams_are_counted_and_survived() -> None:
    server = MotiveServer()
    for junk in (b"", b"\x00", b"\x05\x00\xff\xff", bytes(7), b"\x07\x00\x10\x00" + bytes(3)):
        assert server.handle(junk, ADDR, 0.0) == []
    assert server.counters["rx_bad"] == 5
    assert server.handle(natnet.encode(natnet.ServerInfo()), ADDR, 0.0)  # unrecognized: answered


@pytest.mark.parametrize("version", [(3, 1), (4, 1), (4, 2)])
@pytest.mark.parametrize("up", ["y", "z"])
def test_frames_round_trip_to_the_world(version, up) -> None:
    server = MotiveServer(MotiveSettings(version=version, up_axis=up))
    data = server.frame(samples(2.0), 2.0)
    msg = natnet.decode(data, version)
    assert isinstance(msg, natnet.FrameOfData) and msg.timestamp == pytest.approx(2.0)
    if up == "y":  # Motive's Y-up: world z is Motive's y
        assert msg.rigid_bodies[0].position == pytest.approx((1.0, 0.7, -2.0))
    world = to_mocap_frame(msg, up, received_s=0.0)
    a, b, c = world.bodies
    assert np.allclose(a.position, [1.0, 2.0, 0.7], atol=1e-6) and a.tracking_valid
    assert np.allclose(b.quaternion, Q45, atol=1e-6)
    assert not c.tracking_valid  # occluded: tracking-valid bit cleared
    if version >= (4, 1):
        assert msg.precision_timestamp_s == 2
    assert server.frame(samples(), 2.01) != data and server.frame_number == 2


def test_settings_are_checked() -> None:
    MotiveSettings(rate_hz=360.0)
    with pytest.raises(MotiveError, match="rate_hz"):
        MotiveSettings(rate_hz=400.0)
    with pytest.raises(natnet.NatNetError, match="not supported"):
        MotiveSettings(version=(2, 9))


async def test_unicast_stream_and_dropped_frames() -> None:
    """Frames reach a unicast client; a dropped frame leaves a gap in the frame numbers.

    Which frames are dropped is recorded as decided, so nothing depends on how fast a busy
    machine runs the stream (its rate is a figure for bench/, not a test).
    """
    dropped: list[bool] = []

    def drop(t: float) -> bool:
        dropped.append(len(dropped) % 10 == 5)  # every tenth frame lost
        return dropped[-1]

    svc = await serve_motive(
        samples, MotiveSettings(multicast=False, rate_hz=200.0, command_port=0), drop=drop
    )
    loop = asyncio.get_running_loop()
    got: list[bytes] = []

    sources: set[tuple[str, int]] = set()

    class Client(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):
            got.append(data)
            if isinstance(natnet.decode(data), natnet.FrameOfData):
                sources.add(addr)

    transport, _ = await loop.create_datagram_endpoint(Client, local_addr=("127.0.0.1", 0))
    try:
        transport.sendto(natnet.encode(natnet.Connect.make()), svc.command_address)
        transport.sendto(natnet.encode(natnet.KeepAlive()), svc.command_address)
        for _ in range(200):  # up to 10 s: enough frames even on a loaded machine
            await asyncio.sleep(0.05)
            if sum(isinstance(natnet.decode(d), natnet.FrameOfData) for d in got) >= 40:
                break
    finally:
        transport.close()
        await svc.close()
    frames = [m for m in map(natnet.decode, got) if isinstance(m, natnet.FrameOfData)]
    assert len(frames) >= 40
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(set(numbers))
    lost = {k + 1 for k, d in enumerate(dropped) if d}  # frame numbers start at 1
    assert lost and not lost & set(numbers)  # a dropped frame never arrives ...
    sent = set(range(numbers[0], numbers[-1] + 1)) - lost
    assert set(numbers) == sent  # ... and every other one does (loopback)
    # Frames leave from the command port, one SERVERINFO announces: a receiver pins its
    # source check to it and a forger on another port of the same host is foreign.
    assert sources == {tuple(svc.command_address)}


async def test_multicast_on_a_chosen_interface() -> None:
    settings = MotiveSettings(multicast_interface="127.0.0.1", data_port=15711, command_port=0)
    svc = await serve_motive(samples, settings)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        rx.bind(("", 15711))
        mreq = socket.inet_aton("239.255.42.99") + socket.inet_aton("127.0.0.1")
        rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        rx.setblocking(False)
        loop = asyncio.get_running_loop()
        data, addr = await asyncio.wait_for(loop.sock_recvfrom(rx, 65536), 2.0)
        assert addr[0] == "127.0.0.1"  # from the server's address: passes a source filter
        assert isinstance(natnet.decode(data), natnet.FrameOfData)
    finally:
        rx.close()
        await svc.close()


MC_CLIENT = """
import motioncapture
mc = motioncapture.connect("optitrack", {"hostname": "127.0.0.1"})
seen = {}
for _ in range(5):
    mc.waitForNextFrame()
    for name, rb in mc.rigidBodies.items():
        q = rb.rotation
        seen[name] = [float(v) for v in rb.position] + [q.x, q.y, q.z, q.w]
print(repr(seen))
"""


@pytest.mark.parametrize(
    ("version", "multicast", "up"),
    [((4, 1), True, "y"), ((4, 1), False, "z"), ((3, 1), True, "z"), ((3, 1), False, "y")],
)
async def test_real_client_libmotioncapture(version, multicast, up) -> None:
    """libmotioncapture (Crazyswarm2's client) connects, reads the model and streams bodies."""
    pytest.importorskip("motioncapture", reason="test extra 'motioncapture' not installed")
    settings = MotiveSettings(version=version, multicast=multicast, up_axis=up)
    svc = await serve_motive(lambda t: samples(0.0), settings)
    try:
        # its connect blocks holding the GIL: run it in its own process
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", MC_CLIENT, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        out, err = await asyncio.wait_for(proc.communicate(), 15)
    finally:
        await svc.close()
    assert proc.returncode == 0, err.decode()
    seen = eval(out.decode().strip().splitlines()[-1])
    assert set(seen) == {"flapper", "hand"}  # chest occluded: not reported
    expect = (1.0, 0.5, -2.0) if up == "y" else (1.0, 2.0, 0.5)
    assert seen["flapper"][:3] == pytest.approx(expect, abs=1e-5)
    assert seen["hand"][3:] == pytest.approx(
        [0.0, 0.38268343, 0.0, 0.92387953] if up == "y" else list(Q45), abs=1e-5
    )
    assert svc.core.counters["rx"] >= 2 and svc.core.counters["rx_bad"] == 0
