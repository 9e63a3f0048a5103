"""The independent client MAVSDK (PyPI `mavsdk` 4.x, the native C++ library) flies the sim vehicle.

MAVSDK knows nothing of falconryd: it discovers the vehicle from its
HEARTBEATs, arms it, takes off, flies it in OFFBOARD with its own setpoint
stream, lands it, and reads back its telemetry, all over UDP on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # in the `test` extra
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.mocap import MocapAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.mocap import (
    AngleBody,
    Covariance,
    PositionBody,
    VisionPositionEstimate,
)
from mavsdk.plugins.offboard import PositionNedYaw

from falconryd.geometry import enu_to_ned, quat_enu_to_ned, quat_to_euler
from falconryd.sim.flapper import Flapper
from falconryd.sim.mavlink_vehicle import MavlinkVehicle, serve_mavlink

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def first(gen, pred, timeout: float):
    """The first item of an async generator that satisfies pred."""

    async def scan():
        async for item in gen:
            if pred(item):
                return item
        return None

    return await asyncio.wait_for(scan(), timeout)


async def test_mavsdk_connects_arms_takes_off_flies_offboard_and_lands() -> None:
    f = Flapper(seed=11)
    t0 = time.monotonic()

    def clock() -> float:
        return time.monotonic() - t0

    vehicle = MavlinkVehicle(f)
    gcs_port = free_udp_port()
    # PX4 SITL style: the vehicle streams to the offboard API port, MAVSDK listens there.
    server = await serve_mavlink(
        vehicle, "127.0.0.1", 0, clock=clock, step=f.step_to, remote=("127.0.0.1", gcs_port)
    )
    config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    try:
        async with Mavsdk(config) as sdk:
            await sdk.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
            system = await sdk.first_autopilot(timeout_s=5.0)
            assert system is not None, "MAVSDK did not discover the vehicle"
            action, offboard = ActionAsync(system), OffboardAsync(system)
            telemetry, mocap, param = TelemetryAsync(system), MocapAsync(system), ParamAsync(system)

            async def mocap_feed() -> None:  # the drone's pose, as VISION_POSITION_ESTIMATE
                while True:
                    p = enu_to_ned(f.position)
                    roll, pitch, yaw = quat_to_euler(quat_enu_to_ned(f.quaternion))
                    await mocap.set_vision_position_estimate(
                        VisionPositionEstimate(
                            int(clock() * 1e6),
                            PositionBody(*map(float, p)),
                            AngleBody(roll, pitch, yaw),
                            Covariance([float("nan")]),
                            0,
                        )
                    )
                    await asyncio.sleep(0.02)

            feed = asyncio.create_task(mocap_feed())
            try:
                await param.set_param_float("MPC_TKO_SPEED", 0.6)  # PX4 parameter protocol
                assert vehicle.params["MPC_TKO_SPEED"] == pytest.approx(0.6)
                await action.set_takeoff_altitude(0.6)
                assert vehicle.params["MIS_TAKEOFF_ALT"] == pytest.approx(0.6)
                await asyncio.sleep(0.3)
                await action.arm()
                assert await first(telemetry.subscribe_armed(), bool, 3.0)
                await action.takeoff()
                await first(telemetry.subscribe_in_air(), bool, 3.0)
                await asyncio.sleep(1.5)
                assert abs(f.position[2] - 0.6) < 0.15
                # OFFBOARD: MAVSDK streams the setpoint itself once one is set.
                await offboard.set_position_ned(PositionNedYaw(0.3, 0.5, -0.9, 90.0))
                await offboard.start()
                assert vehicle.mode_name == "OFFBOARD"
                await asyncio.sleep(3.0)
                np.testing.assert_allclose(f.position, [0.5, 0.3, 0.9], atol=0.15)
                pv = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True, 2.0)
                est_ned = enu_to_ned(f.estimate_position)
                got = [pv.position.north_m, pv.position.east_m, pv.position.down_m]
                np.testing.assert_allclose(got, est_ned, atol=0.05)
                await action.land()
                await first(telemetry.subscribe_in_air(), lambda air: not air, 6.0)
                assert f.position[2] < 0.03
                # PX4 auto-disarms after landing: MAVSDK sees it in the HEARTBEAT.
                await first(telemetry.subscribe_armed(), lambda armed: not armed, 4.0)
            finally:
                feed.cancel()
    finally:
        await server.close()
    modes = [e.split(" ")[0] for _, e in vehicle.events]
    assert modes == ["AUTO.TAKEOFF", "AUTO.LOITER", "OFFBOARD", "AUTO.LAND", "AUTO.READY"]
    # Every COMMAND_LONG MAVSDK sent got an answer (unsupported ones included).
    assert vehicle.stats["rx COMMAND_LONG"] == sum(
        n for k, n in vehicle.stats.items() if k.startswith("cmd ")
    )
