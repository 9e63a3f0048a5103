"""The asyncio NatNet receiver against a real UDP NatNet server on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import time
from collections.abc import Callable

import numpy as np
import pytest

from falconryd.config import MocapSettings
from falconryd.mocap import natnet as nn
from falconryd.mocap.receiver import MocapError, MocapReceiver, multicast_socket
from falconryd.scene import MocapFrame

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

BODIES = {"flapper": 1, "hand": 2, "chest": 3}


class FakeMotive(asyncio.DatagramProtocol):
    """A minimal NatNet server speaking real bytes: answers the handshake, records clients."""

    def __init__(self, multicast: bool, data_port: int = 0, version: nn.Version = (4, 1)) -> None:
        self.multicast = multicast
        self.data_port = data_port
        self.version = version
        self.transport: asyncio.DatagramTransport | None = None
        self.client: tuple[str, int] | None = None
        self.seen: list[type] = []
        self.frame_number = 0
        # Motive's clock runs whether or not a test sends frames: a stamp from frame counts
        # (n / 120) would make a frame sent a second after the last one look a second late,
        # and the receiver rightly drops late frames (a stale backlog).
        self.clock: Callable[[], float] = time.monotonic  # a test with its own clock sets it
        self._t0: float | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        msg = nn.decode(data, self.version)
        self.seen.append(type(msg))
        self.client = addr
        reply: nn.Message | None = None
        if isinstance(msg, nn.Connect):
            reply = nn.ServerInfo(
                natnet_version=(*self.version, 0, 0),
                multicast=self.multicast,
                data_port=self.data_port,
                clock_frequency_hz=1_000_000,
            )
        elif isinstance(msg, nn.RequestModelDef):
            reply = nn.ModelDef(tuple(nn.RigidBodyDescription(n, i) for n, i in BODIES.items()))
        elif isinstance(msg, nn.Request) and msg.command.startswith("Bitstream,"):
            self.version = nn.parse_version(msg.command.split(",")[1])  # as Motive 3+ does
            reply = nn.Response.of_int(0)
        if reply is not None:
            self.transport.sendto(nn.encode(reply, self.version), addr)

    def frame(self, params: int = 0, y: float = 1.5) -> bytes:
        self.frame_number += 1
        if self._t0 is None:
            self._t0 = self.clock()
        t = self.clock() - self._t0
        rbs = tuple(
            nn.RigidBody(i, 0.1 * i, y, -0.2, 0.0, 0.0, 0.0, 1.0, 0.0005, 1) for i in (1, 2, 3)
        )
        ticks = int(t * 1e6)
        return nn.encode(
            nn.FrameOfData(
                self.frame_number,
                rigid_bodies=rbs,
                timestamp=t,
                stamp_mid_exposure=ticks,
                stamp_data_received=ticks + 1000,
                stamp_transmit=ticks + 4000,
                params=params,
            ),
            self.version,
        )

    def send_frame(self, **kw: object) -> None:
        assert self.client is not None
        self.transport.sendto(self.frame(**kw), self.client)


async def start_motive(port: int = 0, **kw: object) -> tuple[FakeMotive, int]:
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(
        lambda: FakeMotive(**kw), local_addr=("127.0.0.1", port)
    )
    return proto, proto.transport.get_extra_info("sockname")[1]


async def until(cond: Callable[[], bool], timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


def settings(port: int, **kw: object) -> MocapSettings:
    base = dict(
        server_address="127.0.0.1",
        local_interface="127.0.0.1",
        command_port=port,
        multicast=False,
        up_axis="y",
        silence_timeout_s=0.3,
        keepalive_period_s=0.1,
    )
    base.update(kw)
    return dataclasses.replace(MocapSettings(), **base)


@contextlib.asynccontextmanager
async def running(rx: MocapReceiver):
    task = asyncio.create_task(rx.run())
    try:
        yield rx
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_unicast_handshake_frames_keepalive_and_conversion() -> None:
    motive, port = await start_motive(multicast=False)
    got: list[MocapFrame] = []
    rx = MocapReceiver(settings(port), got.append)
    async with running(rx):
        await asyncio.wait_for(rx.ready.wait(), 3.0)
        assert rx.body_ids == BODIES
        assert rx.resolve("hand") == 2 and rx.resolve(3) == 3 and rx.resolve("nope") is None
        assert rx.version == (4, 1)
        for _ in range(5):
            motive.send_frame()
            await asyncio.sleep(0.01)
        await until(lambda: len(got) >= 5)
        await until(lambda: motive.seen.count(nn.KeepAlive) >= 2)  # unicast keep-alives
        f = got[-1]
        assert f.frame_number == 5
        b = f.body(2)
        assert np.allclose(b.position, [0.2, 0.2, 1.5], atol=1e-6)  # Y-up (0.2,1.5,-0.2) → Z-up
        assert f.latency_s == pytest.approx(0.004)  # (transmit − mid-exposure) / clock
        st = rx.stats(time.monotonic())
        assert st["state"] == "streaming" and st["frames"] == 5
        assert st["bodies"]["2"]["name"] == "hand"
    motive.transport.close()


async def test_spoofed_source_dropped_and_malformed_counted_while_stream_goes_on() -> None:
    motive, port = await start_motive(multicast=False)
    got: list[MocapFrame] = []
    rx = MocapReceiver(settings(port), got.append)
    async with running(rx):
        await asyncio.wait_for(rx.ready.wait(), 3.0)
        client = motive.client
        spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            spoof.bind(("127.0.0.2", 0))  # another loopback address: not the configured server
        except OSError as exc:
            pytest.fail(f"cannot bind 127.0.0.2 for the spoof test: {exc}")
        spoof.sendto(motive.frame(y=9.0), client)
        spoof.close()
        await until(lambda: rx.counters["foreign"] == 1)
        motive.transport.sendto(b"\x07\x00\x10\x00garbage-garbage!", client)
        motive.transport.sendto(b"\x01", client)
        await until(lambda: rx.counters["malformed"] == 2)
        motive.send_frame()
        await until(lambda: len(got) == 1)
        assert got[0].body(1).position[2] == pytest.approx(1.5)  # not the spoofed 9.0
    motive.transport.close()


async def test_tracked_models_changed_asks_for_model_def_again() -> None:
    motive, port = await start_motive(multicast=False)
    rx = MocapReceiver(settings(port), lambda f: None)
    async with running(rx):
        await asyncio.wait_for(rx.ready.wait(), 3.0)
        before = motive.seen.count(nn.RequestModelDef)
        motive.send_frame(params=0x02)
        await until(lambda: motive.seen.count(nn.RequestModelDef) == before + 1)
    motive.transport.close()


async def test_server_restart_is_survived() -> None:
    motive, port = await start_motive(multicast=False)
    got: list[MocapFrame] = []
    rx = MocapReceiver(settings(port), got.append)
    async with running(rx):
        await asyncio.wait_for(rx.ready.wait(), 3.0)
        motive.send_frame()
        await until(lambda: len(got) == 1)
        motive.transport.close()  # Motive goes away ...
        await until(lambda: rx.state == "connecting", timeout=2.0)
        assert not rx.ready.is_set() and rx.counters["reconnects"] == 1
        motive2, _ = await start_motive(port=port, multicast=False)  # ... and comes back
        await asyncio.wait_for(rx.ready.wait(), 3.0)
        motive2.send_frame()  # its frame numbers start again at 1
        await until(lambda: len(got) == 2)
        assert got[-1].frame_number == 1
    motive2.transport.close()


async def test_multicast_where_the_kernel_allows() -> None:
    group, data_port = "239.255.42.99", _free_port()
    s = settings(0, multicast=True, multicast_group=group, data_port=data_port)
    try:
        multicast_socket(s).close()
    except MocapError as exc:
        print(f"multicast not available here: {exc}")
        pytest.skip(f"kernel refuses to join {group} on 127.0.0.1: {exc}")
    motive, port = await start_motive(multicast=True, data_port=data_port)
    got: list[MocapFrame] = []
    rx = MocapReceiver(dataclasses.replace(s, command_port=port), got.append)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    sender.bind(("127.0.0.1", 0))
    async with running(rx):
        await asyncio.wait_for(rx.ready.wait(), 3.0)
        for _ in range(50):
            sender.sendto(motive.frame(), (group, data_port))
            await asyncio.sleep(0.01)
            if got:
                break
        if not got:
            pytest.skip("joined the group but the kernel did not loop multicast back on lo")
        assert got[0].body(3) is not None
        assert motive.seen.count(nn.KeepAlive) == 0  # no keep-alives in multicast mode
    sender.close()
    motive.transport.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_newest_frame_wins_without_a_queue() -> None:
    """Frames arriving faster than the consumer runs replace each other (counted)."""

    async def main() -> None:
        motive, port = await start_motive(multicast=False)
        got: list[MocapFrame] = []
        rx = MocapReceiver(settings(port), got.append)
        async with running(rx):
            await asyncio.wait_for(rx.ready.wait(), 3.0)
            for _ in range(20):  # a burst within one loop iteration of the receiver
                rx.transport._datagram(motive.frame(), ("127.0.0.1", port))
            await until(lambda: len(got) >= 1)
            await asyncio.sleep(0.02)
            assert got[-1].frame_number == 20
            assert rx.counters["superseded"] == 20 - len(got)
        motive.transport.close()

    asyncio.run(main())


async def test_configured_bitstream_version_is_requested() -> None:
    motive, port = await start_motive(multicast=False, version=(4, 1))
    got: list[MocapFrame] = []
    rx = MocapReceiver(settings(port, natnet_version="4.2"), got.append)
    async with running(rx):
        await asyncio.wait_for(rx.ready.wait(), 3.0)
        assert motive.version == (4, 2) and rx.version == (4, 2)
        motive.send_frame()  # now in the 4.2 layout
        await until(lambda: len(got) == 1)
        assert rx.counters["malformed"] == 0
    motive.transport.close()


async def test_against_the_project_fake_motive_y_up_round_trip() -> None:
    """falconryd.sim.motive streams world poses as Motive does (Y-up); we get the world back."""
    from falconryd.geometry import quat_from_euler
    from falconryd.scene import RigidBodySample
    from falconryd.sim.motive import MotiveSettings, serve_motive

    q = quat_from_euler(0.1, -0.2, 0.7)
    poses = {1: np.array([0.5, -1.0, 1.2]), 2: np.array([0.1, 0.4, 1.1]), 3: np.array([0, 0, 1.4])}

    def source(t: float) -> list[RigidBodySample]:
        return [RigidBodySample(i, p, q) for i, p in poses.items()]

    ms = MotiveSettings(up_axis="y", multicast=False, command_port=0, data_port=_free_port())
    service = await serve_motive(source, ms)
    got: list[MocapFrame] = []
    rx = MocapReceiver(settings(service.command_address[1], up_axis="y"), got.append)
    try:
        async with running(rx):
            await asyncio.wait_for(rx.ready.wait(), 3.0)
            assert rx.body_ids == {"flapper": 1, "hand": 2, "chest": 3}
            await until(lambda: len(got) >= 5)
    finally:
        await service.close()
    f = got[-1]
    for i, p in poses.items():
        b = f.body(i)
        assert np.allclose(b.position, p, atol=1e-6)
        assert abs(float(np.dot(b.quaternion, q))) == pytest.approx(1.0, abs=1e-6)
    assert rx.counters["malformed"] == 0 and rx.counters["foreign"] == 0


def test_bad_version_setting_is_named() -> None:
    with pytest.raises(nn.NatNetError, match="version"):
        MocapReceiver(dataclasses.replace(MocapSettings(), natnet_version="9.9"), print)
