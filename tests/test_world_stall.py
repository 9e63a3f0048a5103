"""A stalled world hears the radio when it spoke: datagrams reach the drone at their arrival time.

The world process is stalled here by blocking its event loop (what SIGSTOP or a
starved host does to it); a real UDP socket keeps receiving meanwhile. On
wake-up the world catches up on its grid and hands each waiting datagram to
the vehicle at the kernel's receive time, so the drone's firmware sees no
radio silence the radio never had — and the world still reports its lag.
"""

from __future__ import annotations

import asyncio
import os
import socket
import time
from pathlib import Path

import pytest
from _world import spawn_world

from falconryd.radio import crtp
from falconryd.sim.crtp_vehicle import CrtpVehicle, serve_crtp
from falconryd.sim.scenarios import load_scenario
from falconryd.sim.world_process import PHYSICS_PERIOD_S, WorldOptions, WorldProcess

pytestmark = pytest.mark.wallclock

STALL_S = 0.6


async def test_datagrams_sent_during_a_stall_arrive_at_their_time() -> None:
    wp = WorldProcess(load_scenario("palm-landing"), 0, WorldOptions())
    vehicle = CrtpVehicle(wp.world.flapper)
    server = await serve_crtp(vehicle, "127.0.0.1", 0, wp.clock, wp.advance)
    wp.supervisors = [vehicle.supervise]
    wp.inbound = [server.receive_pending]
    wp.measuring = True
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        wp.advance(wp.clock())
        await asyncio.sleep(0.05)
        commander = wp.world.flapper.commander
        sent_at = []
        # The loop is blocked (the world stalled): three setpoints go out 0.2 s apart.
        for k in range(3):
            before = wp.clock()
            client.sendto(crtp.position_setpoint(0.0, 0.0, 0.5 + k, 0.0), server.address)
            sent_at.append((before, wp.clock()))
            time.sleep(STALL_S / 3)
        woke = wp.clock()
        seen: list[tuple[float, float]] = []
        real_set = commander.set_streamed

        def spy(sp, now):  # what the firmware was told, and when
            seen.append((sp.z, now))
            real_set(sp, now)

        commander.set_streamed = spy
        await asyncio.sleep(0.05)  # the loop runs again: the world catches up
    finally:
        client.close()
        await server.close()
    assert [z for z, _ in seen] == [0.5, 1.5, 2.5]
    # at its arrival (on the world's 2 ms grid: a step either side; the kernel's stamp is on
    # the wall clock, turned into ours: a millisecond more), not at wake-up, 0.2-0.6 s later
    slack = PHYSICS_PERIOD_S + 1e-3
    for (_, now), (before, after) in zip(seen, sent_at, strict=True):
        assert before - slack <= now <= after + slack, (before, now, after)
    assert woke - sent_at[0][1] >= STALL_S * 0.6  # it really was stalled
    # the stall is still the simulator's to report
    assert wp.lag_max_s >= STALL_S * 0.9


async def test_the_mavlink_endpoint_also_delivers_at_arrival() -> None:
    """The same on the MAVLink endpoint: each peer is heard at the time it spoke."""
    from falconryd.sim.mavlink_vehicle import MavlinkVehicle, serve_mavlink

    wp = WorldProcess(load_scenario("palm-landing"), 0, WorldOptions())
    vehicle = MavlinkVehicle(wp.world.flapper)
    server = await serve_mavlink(vehicle, "127.0.0.1", 0, clock=wp.clock, step=wp.advance)
    wp.inbound = [server.receive_pending]
    wp.measuring = True
    clients = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(3)]
    try:
        wp.advance(wp.clock())
        await asyncio.sleep(0.05)
        sent_at = []
        for c in clients:  # the loop is blocked: the world stalls while they speak
            before = wp.clock()
            c.sendto(b"\xfe\x00", server.address)  # not MAVLink: heard all the same
            sent_at.append((before, wp.clock()))
            time.sleep(STALL_S / 3)
        await asyncio.sleep(0.05)
        heard = [server.peers.get(("127.0.0.1", c.getsockname()[1])) for c in clients]
    finally:
        for c in clients:
            c.close()
        await server.close()
    for h, (before, after) in zip(heard, sent_at, strict=True):
        assert h is not None and before - 1e-3 <= h <= after + 1e-3, (before, h, after)
    assert wp.lag_max_s >= STALL_S * 0.9


async def test_a_stall_is_measured_when_a_datagram_wakes_the_world_first() -> None:
    """The endpoint's reader may run before the world's own timer after a stall: delivering
    the first datagram at its (early) arrival must still count the lag up to now."""
    wp = WorldProcess(load_scenario("palm-landing"), 0, WorldOptions())
    vehicle = CrtpVehicle(wp.world.flapper)
    server = await serve_crtp(vehicle, "127.0.0.1", 0, wp.clock, wp.advance)
    wp.inbound = [server.receive_pending]
    wp.measuring = True
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        wp.advance(wp.clock())
        client.sendto(crtp.position_setpoint(0.0, 0.0, 0.5, 0.0), server.address)
        time.sleep(STALL_S)  # the world stalls after it came
        server.receive_pending()  # the reader runs first
    finally:
        client.close()
        await server.close()
    assert wp.lag_max_s >= STALL_S * 0.9


def test_a_delivery_that_reenters_keeps_the_order() -> None:
    """A delivery steps the world, and the world drains its endpoints before it steps: that
    nested drain must not hand over a datagram that came after the rest of the batch
    (cflib's log-block create, then start: in the other order the drone never streams its
    telemetry — `Error 2 when starting id=122`)."""
    from falconryd.sim.stamped_udp import StampedUdp

    udp = StampedUdp("127.0.0.1", 0)
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got: list[bytes] = []

    def to(data: bytes, addr, now: float) -> None:
        got.append(data)
        if data == b"A":  # "C" arrives while A is delivered; the world then drains again
            client.sendto(b"C", udp.address)
            time.sleep(0.01)
            udp.deliver(time.monotonic, to)

    try:
        for d in (b"A", b"B"):
            client.sendto(d, udp.address)
        time.sleep(0.01)
        udp.deliver(time.monotonic, to)
    finally:
        client.close()
        udp.close()
    assert got == [b"A", b"B", b"C"]


@pytest.mark.wallclock
def test_a_held_world_sleeps_until_released() -> None:
    """`--hold` (the scenario waits at t = 0 for the daemon's start): the world waits, it does
    not spin. It spun a core at the raised priority `falconryd sim` gives it, and two such
    runs on this 2-core machine starved their daemons for minutes."""
    proc, ready, _ports = spawn_world("--hold")
    try:
        assert ready["ready"] is True
        stat = Path(f"/proc/{proc.pid}/stat")

        def cpu_s() -> float:  # user + system time of the world so far
            fields = stat.read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

        before, t0 = cpu_s(), time.monotonic()
        time.sleep(2.0)
        used, wall = cpu_s() - before, time.monotonic() - t0
        assert proc.poll() is None
        assert used < 0.25 * wall, f"held world used {used:.2f} s of CPU in {wall:.2f} s"
    finally:
        proc.terminate()
        proc.wait(10)
