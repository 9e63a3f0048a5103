"""MavlinkBackend flying the simulated PX4-style vehicle over real UDP on 127.0.0.1 (real time)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np
import pytest

from falconryd.config import Config, RadioSettings, replace
from falconryd.errors import BackendError
from falconryd.radio.base import open_backend
from falconryd.radio.mavlink import MavlinkBackend
from falconryd.radio.mavlink_codec import MavCodec, mavlink2
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind
from falconryd.sim.flapper import Flapper
from falconryd.sim.vehicles import MavlinkServer, MavlinkVehicle, serve_mavlink

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

M = mavlink2
KEY = bytes(range(100, 132))


@dataclass
class Sim:
    flapper: Flapper
    vehicle: MavlinkVehicle
    server: MavlinkServer
    clock: object

    @property
    def uri(self) -> str:
        host, port = self.server.address
        return f"mavlink+udp://{host}:{port}"


async def start_sim(key: bytes | None = None) -> Sim:
    f = Flapper(seed=5)
    t0 = time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0

    vehicle = MavlinkVehicle(f, signing_key=key)
    server = await serve_mavlink(vehicle, "127.0.0.1", 0, clock=clock, step=f.step_to)
    return Sim(f, vehicle, server, clock)


@pytest.fixture
async def sim() -> AsyncIterator[Sim]:
    s = await start_sim()
    yield s
    await s.server.close()


def radio(uri: str, **changes: object) -> RadioSettings:
    return replace(Config().radio, uri=uri, **changes)


async def feed_poses(backend: MavlinkBackend, f: Flapper, hz: float = 100.0) -> None:
    """The mocap: the drone's true pose at `hz`, as the daemon forwards it."""
    period = 1.0 / hz
    t0 = time.monotonic()
    k = 0
    while True:
        backend.send_pose(f.position, f.quaternion, time.monotonic())
        k += 1
        await asyncio.sleep(max(0.0, t0 + k * period - time.monotonic()))


async def wait_for(cond, timeout: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


async def test_takeoff_setpoints_and_landing_over_udp(sim: Sim) -> None:
    f, veh = sim.flapper, sim.vehicle
    async with open_backend(sim.uri, radio(sim.uri)) as backend:
        assert isinstance(backend, MavlinkBackend)
        assert veh.params["EKF2_EVP_NOISE"] == pytest.approx(0.01)  # configure() reached it
        feeder = asyncio.create_task(feed_poses(backend, f))
        try:
            await asyncio.sleep(0.2)
            await backend.perform(RadioAction(ActionKind.ARM))
            await backend.perform(RadioAction(ActionKind.TAKEOFF, height_m=0.7, duration_s=1.5))
            assert veh.params["MPC_TKO_SPEED"] == pytest.approx(0.7 / 1.5, rel=0.05)
            await wait_for(lambda: veh.mode_name == "AUTO.LOITER", 3.0, "takeoff done")
            assert abs(f.position[2] - 0.7) < 0.15
            goal = np.array([0.4, 0.3, 0.9])
            t_end = time.monotonic() + 2.5
            while time.monotonic() < t_end:  # 20 Hz stream, as the daemon's setpoint task does
                backend.send_setpoint(Setpoint(SetpointKind.POSITION, position=goal))
                await asyncio.sleep(0.05)
            assert veh.mode_name == "OFFBOARD"
            assert np.linalg.norm(f.position - goal) < 0.15
            tel = backend.telemetry()
            assert tel.connected and tel.state == "flying"
            assert np.linalg.norm(tel.position - f.estimate_position) < 0.1
            await backend.perform(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=1.2))
            await wait_for(lambda: not f.flying, 3.0, "touchdown")
            await backend.perform(RadioAction(ActionKind.STOP_MOTORS))
            assert not veh.armed and f.position[2] < 0.03
        finally:
            feeder.cancel()
    assert backend.proto.counters["setpoints_sent"] >= 40


async def test_pose_forwarding_reaches_the_estimator_at_the_configured_rate(sim: Sim) -> None:
    uri = sim.uri
    async with open_backend(uri, radio(uri, mavlink_pose_rate_hz=40.0)) as backend:
        feeder = asyncio.create_task(feed_poses(backend, sim.flapper, hz=120.0))
        await asyncio.sleep(2.1)
        feeder.cancel()
        await asyncio.sleep(0.05)
        # 120 Hz mocap decimated to 40 Hz. Never above the rate; below it only by the loop
        # stalls of this shared machine (a stalled loop's burst of stale frames is, rightly,
        # forwarded as one pose). The exact rate under jitter is tested sans-IO.
        rate = sim.vehicle.pose_rate_hz(sim.clock(), window_s=1.5)
        assert 5.0 <= rate <= 41.0  # exact rate: sans-IO; a wall clock proves "never above"
        assert len(sim.vehicle.pose_times) == backend.proto.counters["poses_sent"]
        # ... and the estimator took them: it knows where the drone is.
        assert sim.flapper.last_pose_t > sim.clock() - 0.2


async def test_lost_link_is_noticed_within_one_second_and_recovers(sim: Sim) -> None:
    async with open_backend(sim.uri, radio(sim.uri)) as backend:
        await asyncio.sleep(0.3)
        assert backend.telemetry().connected
        sim.server.paused = True  # the vehicle goes silent (radio out of range)
        t_silent = time.monotonic()
        await wait_for(lambda: not backend.telemetry().connected, 2.0, "link loss")
        noticed = time.monotonic() - t_silent
        assert noticed <= 1.0
        tel = backend.telemetry()
        assert tel.state == "lost" and "link lost" in (tel.last_error or "")
        assert tel.counters["link_losses"] == 1
        sim.server.paused = False
        await wait_for(lambda: backend.telemetry().connected, 2.0, "link back")


async def test_signing_rejects_an_injected_unsigned_command(tmp_path) -> None:
    sim = await start_sim(key=KEY)
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY.hex())
    try:
        settings = radio(sim.uri, signing_key_file=str(key_file))
        async with open_backend(sim.uri, settings) as backend:
            feeder = asyncio.create_task(feed_poses(backend, sim.flapper))
            await asyncio.sleep(0.2)
            await backend.perform(RadioAction(ActionKind.ARM))  # signed: accepted
            assert sim.vehicle.armed
            # An attacker on the same network sends an unsigned kill (force disarm).
            attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            attacker.setblocking(False)
            kill = M.MAVLink_command_long_message(1, 1, 400, 0, 0.0, 21196.0, 0, 0, 0, 0, 0)
            attacker.sendto(MavCodec(255, 190).pack(kill, 0.0), sim.server.address)
            await asyncio.sleep(0.3)  # let the vehicle handle it (and answer, if it would)
            acked = []
            with contextlib.suppress(BlockingIOError):
                while True:
                    msgs = MavCodec(0, 0).parse(attacker.recv(2048))
                    acked += [m for m in msgs if m.get_type() == "COMMAND_ACK"]
            attacker.close()
            feeder.cancel()
            assert sim.vehicle.armed
            assert acked == []  # not even an answer
            assert sim.vehicle.codec.errors["bad signature"] >= 1
            assert backend.telemetry().connected  # the signed link itself is fine
    finally:
        await sim.server.close()


async def test_wrong_key_cannot_connect(tmp_path) -> None:
    sim = await start_sim(key=KEY)
    key_file = tmp_path / "other.key"
    key_file.write_text(bytes(32).hex())
    try:
        settings = radio(sim.uri, signing_key_file=str(key_file), connect_timeout_s=0.6)
        with pytest.raises(BackendError, match="no HEARTBEAT"):
            async with open_backend(sim.uri, settings):
                pass
    finally:
        await sim.server.close()


async def test_silent_peer_times_out_with_a_clear_error() -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))  # bound, never answers
    uri = f"mavlink+udp://127.0.0.1:{s.getsockname()[1]}"
    t0 = time.monotonic()
    with pytest.raises(BackendError, match=r"no HEARTBEAT .* within 0.5 s"):
        async with open_backend(uri, radio(uri, connect_timeout_s=0.5)):
            pass
    assert time.monotonic() - t0 < 5.0  # 0.5 s asked, 10 s by default: room for a busy machine
    s.close()


async def test_serial_without_pyserial_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "serial", None)  # import serial → ImportError
    uri = "mavlink+serial:///dev/ttyACM0?baud=921600"
    with pytest.raises(BackendError, match=r"needs pyserial \(pip install pyserial\)"):
        async with open_backend(uri, radio(uri)):
            pass


def test_bad_uri_and_key_file_name_the_problem(tmp_path) -> None:
    with pytest.raises(BackendError, match="signing_key_file"):
        open_backend("mavlink+udp://127.0.0.1:1", radio("x", signing_key_file=str(tmp_path)))


async def test_missing_port_is_a_clear_error() -> None:
    with pytest.raises(BackendError, match="needs a port"):
        async with open_backend("mavlink+udp://127.0.0.1", radio("mavlink+udp://127.0.0.1")):
            pass


async def test_listen_mode_answers_the_vehicle_that_streams_to_it() -> None:
    """mavlink+udp://:PORT, PX4 SITL style: the vehicle streams to us first."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    f = Flapper(seed=2)
    t0 = time.monotonic()
    vehicle = MavlinkVehicle(f)
    server = await serve_mavlink(
        vehicle,
        "127.0.0.1",
        0,
        clock=lambda: time.monotonic() - t0,
        step=f.step_to,
        remote=("127.0.0.1", port),
    )
    try:
        uri = f"mavlink+udp://:{port}"
        async with open_backend(uri, radio(uri)) as backend:
            feeder = asyncio.create_task(feed_poses(backend, f))
            await asyncio.sleep(0.2)
            await backend.perform(RadioAction(ActionKind.ARM))
            feeder.cancel()
            assert vehicle.armed and backend.telemetry().state == "armed"
    finally:
        await server.close()


async def test_serial_link_over_a_pty() -> None:
    """mavlink+serial:// through pyserial: the vehicle sits on the other end of a pseudo-tty."""
    master, slave = os.openpty()
    os.set_blocking(master, False)
    f = Flapper(seed=4)
    t0 = time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0

    vehicle = MavlinkVehicle(f, stream=True)
    loop = asyncio.get_running_loop()

    def readable() -> None:
        with contextlib.suppress(BlockingIOError):
            now = clock()
            f.step_to(now)
            for reply in vehicle.receive(os.read(master, 4096), now):
                os.write(master, reply)

    async def telemetry() -> None:
        while True:
            now = clock()
            f.step_to(now)
            for d in vehicle.poll(now):
                os.write(master, d)
            await asyncio.sleep(0.01)

    loop.add_reader(master, readable)
    task = asyncio.create_task(telemetry())
    uri = f"mavlink+serial://{os.ttyname(slave)}?baud=921600"
    try:
        async with open_backend(uri, radio(uri)) as backend:
            feeder = asyncio.create_task(feed_poses(backend, f))
            await asyncio.sleep(0.2)
            await backend.perform(RadioAction(ActionKind.ARM))
            feeder.cancel()
            assert vehicle.armed and backend.telemetry().connected
            assert vehicle.params["EKF2_EVA_NOISE"] == pytest.approx(0.06)
    finally:
        task.cancel()
        loop.remove_reader(master)
        os.close(master)
        os.close(slave)


def _attacker_sends(port: int, datagrams: list[bytes]) -> socket.socket:
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    a.setblocking(False)
    for d in datagrams:
        a.sendto(d, ("127.0.0.1", port))
    return a


def _heartbeat(codec: MavCodec) -> bytes:
    hb = M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, M.MAV_STATE_STANDBY, 3
    )
    return codec.pack(hb, time.monotonic())


def _drain(sock: socket.socket) -> int:
    n = 0
    with contextlib.suppress(BlockingIOError):
        while True:
            sock.recv(4096)
            n += 1
    return n


@pytest.mark.parametrize("signed", [True, False])
async def test_listen_mode_junk_first_never_binds_the_attacker(signed: bool, tmp_path) -> None:
    """Issue 12: in listen mode, a 5-byte junk datagram arriving first took the link (the
    emergency stop went to the attacker). Junk, other systems and (signed) unsigned or
    wrongly signed packets never bind; the real vehicle does."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    uri = f"mavlink+udp://:{port}"
    changes: dict = {}
    if signed:
        key_file = tmp_path / "k"
        key_file.write_text(KEY.hex())
        changes["signing_key_file"] = str(key_file)
    hostile = [b"\xfd\x00\x00\x00\x00", _heartbeat(MavCodec(7, 1))]  # junk; wrong system
    if signed:
        hostile += [_heartbeat(MavCodec(1, 1)), _heartbeat(MavCodec(1, 1, signing_key=bytes(32)))]
    backend = open_backend(uri, radio(uri, connect_timeout_s=5.0, **changes))
    connecting = asyncio.create_task(backend.__aenter__())
    await asyncio.sleep(0.2)  # the backend listens
    attacker = _attacker_sends(port, hostile)
    await asyncio.sleep(0.2)
    assert backend._remote is None  # nothing bound by the attack
    f = Flapper(seed=2)
    t0 = time.monotonic()
    vehicle = MavlinkVehicle(f, signing_key=KEY if signed else None)
    server = await serve_mavlink(
        vehicle, "127.0.0.1", 0, clock=lambda: time.monotonic() - t0, step=f.step_to,
        remote=("127.0.0.1", port),
    )  # fmt: skip
    try:
        await connecting
        assert backend._remote == server.address
        feeder = asyncio.create_task(feed_poses(backend, f))
        await asyncio.sleep(0.2)
        _attacker_sends(port, hostile).close()  # after binding: ignored, still nothing sent back
        await backend.perform(RadioAction(ActionKind.ARM))
        assert vehicle.armed
        backend.emergency_stop()
        await wait_for(lambda: not vehicle.armed, 2.0, "the emergency stop at the vehicle")
        feeder.cancel()
        assert _drain(attacker) == 0  # the attacker received nothing, the estop included
        assert backend.proto.counters["rx_unbound_rejected"] >= 2
        assert backend.proto.counters["rx_not_bound_peer"] >= 1
    finally:
        attacker.close()
        await backend.__aexit__(None, None, None)
        await server.close()
