"""The fake Motive is as tolerant as Motive: request forms real clients send, a PyPI NatNet
client in unicast, and the client side of a real Motive session replayed against it."""

from __future__ import annotations

import asyncio
import socket
import struct
import subprocess
import sys

import numpy as np
import pytest
from _data import NATNET

from falconryd.mocap import natnet
from falconryd.mocap.pcap import read_udp
from falconryd.scene import RigidBodySample
from falconryd.sim.motive import MotiveServer, MotiveSettings, serve_motive

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

ADDR = ("127.0.0.1", 40000)
Q45 = (0.0, 0.0, 0.38268343, 0.92387953)

# (declared payload bytes, bytes sent): what OptiTrack's Python sample (0 declared, a NUL
# sent), the PyPI `natnet` client (1 and a NUL), NatNetLib (0 and nothing) and sloppier
# clients send; Motive answers every one.
FORMS = {
    "0-empty": (0, b""),
    "0-nul": (0, b"\0"),
    "1-nul": (1, b"\0"),
    "1-byte": (1, b"x"),
    "1-missing": (1, b""),
}


def _req(msg_id: int, form: str) -> bytes:
    declared, body = FORMS[form]
    return struct.pack("<HH", msg_id, declared) + body


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("version", [(3, 0), (4, 1)])
def test_contentless_requests_in_every_form(form: str, version) -> None:
    server = MotiveServer(MotiveSettings(version=version, multicast=False))
    (mdef,) = server.handle(_req(natnet.MessageId.REQUEST_MODELDEF, form), ADDR, 1.0)
    assert natnet.decode(mdef[0], version).rigid_bodies() == {"flapper": 1, "hand": 2, "chest": 3}
    assert mdef[1] == ADDR
    server.frame([RigidBodySample(1, np.array([1.0, 2.0, 0.5]), np.array(Q45))], 1.0)
    (frame,) = server.handle(_req(natnet.MessageId.REQUEST_FRAMEOFDATA, form), ADDR, 1.0)
    assert isinstance(natnet.decode(frame[0], version), natnet.FrameOfData)
    assert server.handle(_req(natnet.MessageId.KEEPALIVE, form), ADDR, 1.0) == []
    assert ADDR in server.keepalive_addrs and ADDR in server.data_destinations(1.0)
    assert server.handle(_req(natnet.MessageId.DISCONNECT, form), ADDR, 1.5) == []
    assert ADDR not in server.data_destinations(1.5)
    assert server.counters["rx_bad"] == 0


def test_what_stays_malformed_is_still_dropped() -> None:
    server = MotiveServer()
    for junk in (
        struct.pack("<HH", natnet.MessageId.REQUEST_MODELDEF, 2) + b"\0\0",  # 2 bytes: not a form
        struct.pack("<HH", natnet.MessageId.KEEPALIVE, 0) + b"\0\0",
        struct.pack("<HH", natnet.MessageId.FRAMEOFDATA, 1) + b"\0",  # not a request
    ):
        assert server.handle(junk, ADDR, 0.0) == []
    assert server.counters["rx_bad"] == 3


@pytest.mark.parametrize("length", [0, 1, 5, 264, 273])
def test_connect_0_to_273_bytes_from_text_or_sender_block(length: int) -> None:
    server = MotiveServer(MotiveSettings(multicast=False))
    payload = (b"Ping\0" + bytes(range(1, 256)) * 2)[:length]
    (reply,) = server.handle(struct.pack("<HH", 0, length) + payload, ADDR, 0.0)
    assert isinstance(natnet.decode(reply[0], server.version), natnet.ServerInfo)


# The PyPI `natnet` client (pure Python), unicast: it sends CONNECT "Ping", then keeps the
# session alive from its COMMAND socket (KEEPALIVE, 1 declared byte, a NUL) and reads
# frames and model definitions wherever they arrive; its data socket is never announced.
NATNET_CLIENT = """
import sys, time
from natnet import NatNetClient
port = int(sys.argv[1])
c = NatNetClient("127.0.0.1", "127.0.0.1", command_port=port, use_multicast=False)
frames, defs = [], []
c.on_data_frame_received_event.handlers.append(frames.append)
c.on_data_description_received_event.handlers.append(defs.append)
c.connect(timeout=5.0)
c.run_async()
c.request_modeldef()
end = time.monotonic() + 10.0
while time.monotonic() < end and (len(frames) < 20 or not defs):
    time.sleep(0.05)
server = c.server_info is not None
c.shutdown()
last = frames[-1].rigid_bodies if frames else ()
print(repr({
    "server": server,
    "frames": len(frames),
    "bodies": sorted((d.name, d.id_num) for d in (defs[0].rigid_bodies if defs else ())),
    "first": {b.id_num: tuple(b.pos) + tuple(b.rot) for b in last},
    "valid": {b.id_num: b.tracking_valid for b in last},
}))
"""


@pytest.mark.parametrize("version", [(3, 0), (4, 1)])
async def test_pypi_natnet_client_unicast_keepalive_from_command_socket(version) -> None:
    pytest.importorskip("natnet.nat_net_client", reason="test extra: pip install -e '.[test]'")
    samples = [
        RigidBodySample(1, np.array([1.0, 2.0, 0.5]), np.array([0.0, 0.0, 0.0, 1.0])),
        RigidBodySample(2, np.array([0.5, 0.0, 1.2]), np.array(Q45)),
    ]
    # The advertised data port: a socket of ours, so stray frames to it go nowhere shared.
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    settings = MotiveSettings(
        version=version, multicast=False, up_axis="z", command_port=0,
        data_port=sink.getsockname()[1],
    )  # fmt: skip
    svc = await serve_motive(lambda t: samples, settings)
    try:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-c", NATNET_CLIENT, str(svc.command_address[1]),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )  # fmt: skip
        # generous: the client polls every 0.1 s and the machine may be busy
        out, err = await asyncio.wait_for(proc.communicate(), 60)
    finally:
        await svc.close()
        sink.close()
    assert proc.returncode == 0, err.decode()[-2000:]
    seen = eval(out.decode().strip().splitlines()[-1])
    assert seen["server"] and seen["frames"] >= 20
    assert seen["bodies"] == [("chest", 3), ("flapper", 1), ("hand", 2)]
    assert seen["first"][1] == pytest.approx((1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 1.0), abs=1e-6)
    assert seen["first"][2][3:] == pytest.approx(Q45, abs=1e-6)
    assert svc.core.counters["rx_bad"] == 0 and svc.core.counters["rx"] >= 3


def _shape(data: bytes, version) -> tuple:
    """What a reply is, not what it says: message id, size, and a ModelDef's section kinds."""
    msg_id, size = struct.unpack_from("<HH", data)
    msg = natnet.decode(data, version)
    if isinstance(msg, natnet.ModelDef):
        return (msg_id, "kinds", sorted({type(d).__name__ for d in msg.descriptions}))
    if isinstance(msg, natnet.Response | natnet.UnrecognizedRequest | natnet.ServerInfo):
        return (msg_id, size)
    if isinstance(msg, natnet.EchoResponse):
        return (msg_id, size)
    return (msg_id,)


def test_replayed_client_side_of_a_real_session_gets_the_same_reply_shapes() -> None:
    """traffic.pcapng: NatNetLib's requests to Motive 2.1 (NatNet 3.0), sent to the fake.

    Motive answered every request once, in order (the echo and the FrameRate request crossed
    on the wire), so the fake's replies are compared with the real ones position by position.
    """
    session = list(read_udp(NATNET / "traffic.pcapng"))
    version = (3, 0)
    requests = [d for d in session if d.dport == 1510]
    real = [d.payload for d in session if d.sport == 1510]  # replies; frames go to 1511
    fake = MotiveServer(MotiveSettings(version=version, multicast=True))
    mine: list[bytes] = []
    names = []
    for d in requests:
        replies = fake.handle(d.payload, (d.src, d.sport), d.time_s)
        assert [to for _, to in replies] == [(d.src, d.sport)] * len(replies)
        mine += [r for r, _ in replies]
        names.append(natnet.decode(d.payload, version))
    assert len(mine) == len(real) == len(requests) == 16
    for request, got, want in zip(names, mine, real, strict=True):
        g, w = _shape(got, version), _shape(want, version)
        if isinstance(request, natnet.Request) and request.command.startswith("service"):
            # NatNetLib's private handshake; Motive's 9 opaque bytes mean nothing we could
            # imitate: only "a RESPONSE comes back" is compared.
            g, w = g[:1], w[:1]
        assert g == w, request
    kinds = [type(m).__name__ for m in names]
    assert kinds.count("EchoRequest") == 9 and kinds.count("Request") == 4
    assert {"Discovery", "Connect", "RequestModelDef"} <= set(kinds)
