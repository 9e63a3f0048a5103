"""The PX4-style MAVLink vehicle, driven in lockstep (simulated time) by the real protocol bytes.

Every exchange goes through pymavlink's v20 codec on both sides: the
backend's `MavlinkProtocol` packs, the vehicle parses, and back.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from falconryd.geometry import quat_from_euler
from falconryd.radio.mavlink_codec import MavCodec, mavlink2
from falconryd.radio.mavlink_protocol import MavlinkProtocol
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind
from falconryd.sim import mavlink_vehicle
from falconryd.sim.flapper import Flapper
from falconryd.sim.mavlink_vehicle import MavlinkVehicle

M = mavlink2
KEY = bytes(range(32))


class Lockstep:
    """Protocol ↔ vehicle ↔ Flapper on simulated time, 100 Hz, mocap poses at 100 Hz."""

    def __init__(self, seed: int = 1, key: bytes | None = None, **proto_kw: object) -> None:
        self.flapper = Flapper(seed=seed)
        self.vehicle = MavlinkVehicle(self.flapper, signing_key=key, unix_offset_s=1.7e9)
        self.results: list[tuple[int, int | None]] = []
        self.proto = MavlinkProtocol(
            signing_key=key,
            on_command_result=lambda c, r: self.results.append((c, r)),
            unix_offset_s=1.7e9,
            **proto_kw,  # type: ignore[arg-type]
        )
        self.t = 0.0
        self.replies: list[bytes] = []
        self.feed_pose = True

    def send(self, datagrams: list[bytes]) -> None:
        for d in datagrams:
            for r in self.vehicle.receive(d, self.t):
                self.replies.append(r)
                self.proto.receive(r, self.t)

    def run(self, until: float, setpoint=None) -> None:
        f = self.flapper
        while self.t < until - 1e-9:
            self.t = round(self.t + 0.01, 6)
            f.step_to(self.t)
            if self.feed_pose:
                self.send(self.proto.pose(f.position, f.quaternion, self.t, self.t))
            if setpoint is not None:
                self.send(self.proto.setpoint(setpoint(self.t), self.t))
            self.send(self.proto.poll(self.t))
            for d in self.vehicle.poll(self.t):
                self.proto.receive(d, self.t)

    def act(self, kind: ActionKind, **kw: float) -> None:
        self.send(self.proto.action(RadioAction(kind, **kw), self.t))

    def takeoff(self, height: float = 1.0, duration: float = 2.0) -> None:
        self.run(self.t + 0.3)
        self.act(ActionKind.ARM)
        self.act(ActionKind.TAKEOFF, height_m=height, duration_s=duration)
        self.run(self.t + duration + 0.5)


def gcs_command(codec: MavCodec, command: int, *params: float, now: float = 0.0) -> bytes:
    p = [*params, *([0.0] * (7 - len(params)))]
    return codec.pack(M.MAVLink_command_long_message(1, 1, command, 0, *p), now)


def acks(codec: MavCodec, replies: list[bytes]) -> list[tuple[int, int]]:
    out = []
    for r in replies:
        for m in codec.parse(r):
            if m.get_type() == "COMMAND_ACK":
                out.append((m.command, m.result))
    return out


def test_flies_takeoff_offboard_setpoints_and_landing() -> None:
    ls = Lockstep()
    ls.takeoff(1.0, 2.0)
    assert ls.vehicle.mode_name == "AUTO.LOITER"
    assert abs(ls.flapper.position[2] - 1.0) < 0.1
    goal = np.array([0.8, -0.4, 1.2])
    ls.run(ls.t + 6.0, lambda t: Setpoint(SetpointKind.POSITION, position=goal, yaw_rad=0.6))
    assert ls.vehicle.mode_name == "OFFBOARD"
    assert np.linalg.norm(ls.flapper.position - goal) < 0.1
    assert abs(math.remainder(ls.flapper.estimate_yaw - 0.6, 2 * math.pi)) < 0.1
    # OFFBOARD was asked for only once setpoints were streaming.
    assert ls.proto.counters["offboard_requests"] == 1
    ls.act(ActionKind.LAND, height_m=0.0, duration_s=2.0)
    ls.run(ls.t + 5.0)
    assert ls.flapper.position[2] < 0.02
    assert not ls.flapper.flying
    assert not ls.vehicle.armed  # PX4's auto-disarm after landing
    modes = [e for _, e in ls.vehicle.events]
    assert [m.split(" ")[0] for m in modes] == [
        "AUTO.TAKEOFF",
        "AUTO.LOITER",
        "OFFBOARD",
        "AUTO.LAND",
        "AUTO.READY",
    ]
    assert all(r == M.MAV_RESULT_ACCEPTED for _, r in ls.results)
    assert ls.proto.tel.state == "disarmed"


def test_a_repeated_takeoff_during_the_takeoff_is_accepted_and_does_not_restart_it() -> None:
    """A client's retry after a lost COMMAND_ACK (PX4: the mode stays AUTO_TAKEOFF)."""
    ls = Lockstep()
    ls.run(0.3)
    ls.act(ActionKind.ARM)
    codec = MavCodec(system_id=255, component_id=190)
    ls.send([gcs_command(codec, M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, 1.0, now=ls.t)])
    ls.run(ls.t + 1.0)
    z = float(ls.flapper.position[2])
    assert ls.vehicle.mode_name == "AUTO.TAKEOFF" and z > 0.05
    ls.replies.clear()
    ls.send([gcs_command(codec, M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, 1.0, now=ls.t)])
    assert acks(codec, ls.replies) == [(M.MAV_CMD_NAV_TAKEOFF, M.MAV_RESULT_ACCEPTED)]
    ls.run(ls.t + 3.0)
    assert ls.vehicle.mode_name == "AUTO.LOITER" and abs(ls.flapper.position[2] - 1.0) < 0.1


@pytest.mark.parametrize("how", ["nav_land", "set_mode"])
def test_a_repeated_land_during_the_land_is_accepted_and_does_not_restart_it(how: str) -> None:
    """A retry after a lost COMMAND_ACK, or the daemon's land sent again: PX4's Commander
    accepts the mode it is in, and its Navigator starts the land (from where the drone is,
    at rest) only on the change into AUTO.LAND. Restarting it mid-descent brakes the drone
    and bounces it back up (the lockstep loss battery's "climbs during the land")."""
    ls = Lockstep()
    ls.takeoff(1.0, 2.0)
    codec = MavCodec(system_id=255, component_id=190)

    def land() -> None:
        if how == "nav_land":
            ls.send([gcs_command(codec, M.MAV_CMD_NAV_LAND, *[math.nan] * 6, 0.0, now=ls.t)])
        else:
            main, sub = mavlink_vehicle.MODE_LAND
            mode = float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
            ls.send([gcs_command(codec, M.MAV_CMD_DO_SET_MODE, mode, main, sub, now=ls.t)])

    land()
    ls.run(ls.t + 1.5)
    descending = float(ls.flapper.velocity[2])
    assert ls.vehicle.mode_name == "AUTO.LAND" and descending < -0.1
    heights = []
    ls.replies.clear()
    land()
    assert acks(codec, ls.replies)[-1][1] == M.MAV_RESULT_ACCEPTED
    for _ in range(40):
        ls.run(ls.t + 0.02)
        heights.append(float(ls.flapper.position[2]))
    assert all(b < a for a, b in itertools.pairwise(heights)), heights  # no bounce
    assert [e for _, e in ls.vehicle.events].count("AUTO.LAND (NAV_LAND)") <= 1
    ls.run(ls.t + 5.0)
    assert not ls.flapper.flying and ls.flapper.position[2] < 0.02


def test_velocity_feed_forward_reaches_the_firmware_velocity_loop() -> None:
    ls = Lockstep()
    ls.takeoff()
    calls: list[tuple[float, ...]] = []
    original = ls.flapper.setpoint_velocity_world
    ls.flapper.setpoint_velocity_world = lambda *a: (calls.append(a), original(*a))  # type: ignore[method-assign]
    p0 = ls.flapper.estimate_position.copy()
    sp = Setpoint(SetpointKind.POSITION, position=p0, velocity=np.array([0.3, 0.0, 0.0]))
    ls.run(ls.t + 0.6, lambda t: sp)
    assert ls.vehicle.mode_name == "OFFBOARD"
    # v = v_ff + Kp (p_sp - p̂): at p̂ ≈ p_sp the feed-forward dominates, x east.
    vx = [c[0] for c in calls[-20:]]
    assert all(0.0 < v < 0.6 for v in vx)


def test_offboard_is_refused_unless_setpoints_stream() -> None:
    ls = Lockstep()
    ls.takeoff()
    gcs = MavCodec(255, 190)
    mode = (M.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
    assert acks(gcs, ls.vehicle.receive(gcs_command(gcs, *mode), ls.t)) == [
        (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED)
    ]
    sp = Setpoint(SetpointKind.POSITION, position=ls.flapper.estimate_position)
    ls.send(ls.proto.setpoint(sp, ls.t))
    t_stale = ls.t + 0.6
    assert acks(gcs, ls.vehicle.receive(gcs_command(gcs, *mode), t_stale)) == [
        (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_DENIED)
    ]
    ls.t = t_stale
    ls.send(ls.proto.setpoint(sp, t_stale))
    assert acks(gcs, ls.vehicle.receive(gcs_command(gcs, *mode), t_stale + 0.1)) == [
        (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)
    ]
    assert ls.vehicle.mode_name == "OFFBOARD"


def test_offboard_loss_holds_after_one_second_then_lands() -> None:
    ls = Lockstep()
    ls.takeoff()
    goal = np.array([0.3, 0.3, 1.0])
    ls.run(ls.t + 3.0, lambda t: Setpoint(SetpointKind.POSITION, position=goal))
    assert ls.vehicle.mode_name == "OFFBOARD"
    t_last = ls.t
    ls.run(t_last + 0.9)
    assert ls.vehicle.mode_name == "OFFBOARD"  # the last setpoint is held meanwhile
    ls.run(t_last + 1.1)
    assert ls.vehicle.mode_name == "AUTO.LOITER"
    t_hold, when = next((t, e) for t, e in ls.vehicle.events if "lost" in e)
    assert "failsafe" in when and 1.0 <= t_hold - t_last <= 1.02
    hold_at = ls.flapper.position.copy()
    ls.run(t_last + 1.0 + 4.9)
    assert ls.vehicle.mode_name == "AUTO.LOITER"
    assert np.linalg.norm(ls.flapper.position - hold_at) < 0.1  # held, not drifting off
    ls.run(t_last + 1.0 + 5.1)
    assert ls.vehicle.mode_name == "AUTO.LAND"
    ls.run(ls.t + 6.0)
    assert not ls.flapper.flying and ls.flapper.position[2] < 0.02


def test_arming_needs_a_pose_and_disarm_in_the_air_needs_the_kill() -> None:
    ls = Lockstep()
    ls.feed_pose = False
    ls.run(0.5)
    gcs = MavCodec(255, 190)
    arm = M.MAV_CMD_COMPONENT_ARM_DISARM
    assert acks(gcs, ls.vehicle.receive(gcs_command(gcs, arm, 1.0), ls.t)) == [
        (arm, M.MAV_RESULT_DENIED)
    ]
    ls.feed_pose = True
    ls.takeoff()
    assert ls.flapper.flying
    assert acks(gcs, ls.vehicle.receive(gcs_command(gcs, arm, 0.0), ls.t)) == [
        (arm, M.MAV_RESULT_DENIED)
    ]
    assert ls.vehicle.armed
    ls.act(ActionKind.STOP_MOTORS)  # force disarm: 21196
    assert not ls.vehicle.armed and not ls.flapper.armed
    assert ls.results[-1] == (arm, M.MAV_RESULT_ACCEPTED)


def test_emergency_stop_terminates_the_flight() -> None:
    ls = Lockstep()
    ls.takeoff()
    ls.act(ActionKind.EMERGENCY_STOP)
    assert ls.flapper.locked and not ls.vehicle.armed
    assert ls.results[-1] == (M.MAV_CMD_DO_FLIGHTTERMINATION, M.MAV_RESULT_ACCEPTED)
    ls.run(ls.t + 1.0)
    # PX4 reports MAV_STATE_FLIGHT_TERMINATION until a reboot: the ground shows it as such
    assert ls.proto.tel.state == "terminated"


@settings(max_examples=60, deadline=None)
@given(
    command=st.integers(0, 65535),
    params=st.lists(
        st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=7, max_size=7
    ),
)
def test_every_command_long_gets_exactly_one_ack(command: int, params: list[float]) -> None:
    f = Flapper(seed=0)
    veh = MavlinkVehicle(f)
    gcs = MavCodec(255, 190)
    got = acks(gcs, veh.receive(gcs_command(gcs, command, *params), 0.0))
    assert len(got) == 1 and got[0][0] == command


@settings(max_examples=80, deadline=None)
@given(st.binary(max_size=300))
def test_garbage_datagrams_are_survived(data: bytes) -> None:
    veh = MavlinkVehicle(Flapper(seed=0))
    assert veh.receive(data, 0.0) == []
    assert veh.receive(b"\xfd" + data, 0.0) == []


def test_truncated_packet_is_dropped_and_does_not_poison_the_next() -> None:
    veh = MavlinkVehicle(Flapper(seed=0))
    gcs = MavCodec(255, 190)
    good = gcs_command(gcs, M.MAV_CMD_REQUEST_MESSAGE, 148.0)
    assert veh.receive(good[:-5], 0.0) == []
    assert veh.codec.errors["truncated"] == 1
    assert acks(gcs, veh.receive(gcs_command(gcs, M.MAV_CMD_REQUEST_MESSAGE, 148.0), 0.0))


@pytest.mark.parametrize("message", ["odometry", "vision_position_estimate"])
@pytest.mark.parametrize("rpy", [(0.0, 0.0, 0.7), (0.2, -0.3, 2.5), (-0.4, 0.1, -1.9)])
def test_pose_reaches_the_estimator_in_the_world_frame(
    message: str, rpy: tuple[float, float, float]
) -> None:
    f = Flapper(seed=0)
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    f.external_pose = lambda p, q: seen.append((np.asarray(p), np.asarray(q)))  # type: ignore[method-assign]
    veh = MavlinkVehicle(f)
    proto = MavlinkProtocol(pose_message=message)  # type: ignore[arg-type]
    p, q = np.array([1.0, 2.0, 3.0]), quat_from_euler(*rpy)
    for d in proto.pose(p, q, 12.5, 0.0):
        veh.receive(d, 0.0)
    assert len(seen) == 1
    np.testing.assert_allclose(seen[0][0], p, atol=1e-6)
    same = abs(float(np.dot(seen[0][1], q)))  # q and -q are one rotation
    assert same == pytest.approx(1.0, abs=1e-6)
    assert veh.last_pose_usec == 12_500_000


def test_signing_rejects_unsigned_replayed_and_foreign_commands() -> None:
    ls = Lockstep(key=KEY)
    ls.run(0.5)  # signed poses and heartbeats flow
    assert ls.proto.tel.connected
    arm = M.MAV_CMD_COMPONENT_ARM_DISARM
    signed = ls.proto.action(RadioAction(ActionKind.ARM), ls.t)
    ls.send(signed)
    assert ls.vehicle.armed and ls.results[-1] == (arm, M.MAV_RESULT_ACCEPTED)
    # An attacker's unsigned disarm, the same command signed with another key, and a replay:
    unsigned = gcs_command(MavCodec(255, 190), arm, 0.0, 21196.0, now=ls.t)
    foreign = gcs_command(MavCodec(255, 190, signing_key=bytes(32)), arm, 0.0, 21196.0)
    for attack in (unsigned, foreign, *signed):
        assert ls.vehicle.receive(attack, ls.t + 0.01) == []
    assert ls.vehicle.armed
    assert ls.vehicle.codec.errors["bad signature"] == 3
    assert ls.vehicle.stats["rx rejected"] == 3
    # The vehicle signs what it sends (incompat flag 0x01, 13-byte signature block).
    out = ls.vehicle.poll(ls.t + 2.0)
    assert out and all(d[0] == 0xFD and d[2] & 0x01 and len(d) == 12 + d[1] + 13 for d in out)


def test_same_seed_same_flight() -> None:
    def fly() -> np.ndarray:
        ls = Lockstep(seed=7)
        ls.takeoff(0.8, 1.5)
        goal = np.array([0.5, 0.2, 0.9])
        ls.run(ls.t + 2.0, lambda t: Setpoint(SetpointKind.POSITION, position=goal))
        return ls.flapper.position

    np.testing.assert_array_equal(fly(), fly())


def test_message_interval_and_parameters() -> None:
    f = Flapper(seed=0)
    veh = MavlinkVehicle(f)
    gcs = MavCodec(255, 190)
    lpn = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert acks(gcs, veh.receive(gcs_command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e5), 0.0))
    n = 0
    for k in range(1, 201):
        for d in veh.poll(k * 0.01):
            n += sum(m.get_type() == "LOCAL_POSITION_NED" for m in gcs.parse(d))
    assert 19 <= n <= 21  # 10 Hz for 2 s
    proto = MavlinkProtocol()
    replies = []
    for d in proto.configure({"MPC_LAND_SPEED": 0.25, "NOT_A_PARAM": 1.0}, 0.0):
        replies += veh.receive(d, 0.0)
    for r in replies:
        proto.receive(r, 0.0)
    assert veh.params["MPC_LAND_SPEED"] == 0.25
    assert proto.params == {"MPC_LAND_SPEED": 0.25}
    assert proto.pending() == ["PARAM_SET NOT_A_PARAM"]


def test_disarm_after_the_kill_is_accepted_even_while_still_falling() -> None:
    ls = Lockstep()
    ls.takeoff()
    ls.act(ActionKind.STOP_MOTORS)
    assert ls.flapper.flying  # motors off, not yet down
    ls.act(ActionKind.DISARM)
    assert ls.results[-1] == (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED)
