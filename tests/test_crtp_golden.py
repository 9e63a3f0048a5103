"""CrtpProtocol's packets are byte-identical to what cflib 0.1.34 itself sends."""

from __future__ import annotations

import itertools
import math
import struct

import numpy as np
import pytest
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander
from cflib.crazyflie.localization import Localization
from cflib.crazyflie.param import Param
from cflib.crazyflie.supervisor import Supervisor
from hypothesis import given, settings
from hypothesis import strategies as st

from falconryd.radio import crtp
from falconryd.radio.crtp import CrtpError, CrtpProtocol
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind


class _Platform:
    def get_protocol_version(self) -> int:
        return 12


class FakeCrazyflie:
    """Just enough of cflib's Crazyflie for its senders: captures every packet as bytes."""

    def __init__(self) -> None:
        self.platform = _Platform()
        self.sent: list[bytes] = []

    def add_port_callback(self, port, cb) -> None:
        pass

    def send_packet(self, pk, expected_reply=(), resend=False, timeout=0.2) -> None:
        self.sent.append(bytes((pk.header,)) + bytes(pk.data))


@pytest.fixture
def cf() -> FakeCrazyflie:
    return FakeCrazyflie()


def _one(cf: FakeCrazyflie) -> bytes:
    assert len(cf.sent) == 1
    return cf.sent.pop()


floats = st.floats(-50, 50, allow_nan=False, width=32)


@settings(max_examples=40, deadline=None)
@given(x=floats, y=floats, z=floats, yaw=floats)
def test_position_setpoint_matches_cflib(x, y, z, yaw) -> None:
    cf = FakeCrazyflie()
    Commander(cf).send_position_setpoint(x, y, z, yaw)
    assert crtp.position_setpoint(x, y, z, yaw) == _one(cf)
    sp = Setpoint(SetpointKind.POSITION, position=np.array([x, y, z]), yaw_rad=math.radians(yaw))
    (got,) = CrtpProtocol().setpoint(sp, 0.0)
    Commander(cf).send_position_setpoint(x, y, z, math.degrees(math.radians(yaw)))
    assert got == _one(cf)


@settings(max_examples=40, deadline=None)
@given(vx=floats, vy=floats, vz=floats, rate=floats)
def test_velocity_hover_stop_notify_match_cflib(vx, vy, vz, rate) -> None:
    cf = FakeCrazyflie()
    c = Commander(cf)
    c.send_velocity_world_setpoint(vx, vy, vz, rate)
    assert crtp.velocity_world_setpoint(vx, vy, vz, rate) == _one(cf)
    c.send_hover_setpoint(vx, vy, rate, vz)
    assert crtp.hover_setpoint(vx, vy, rate, vz) == _one(cf)
    c.send_stop_setpoint()
    assert crtp.stop_setpoint() == _one(cf)
    c.send_notify_setpoint_stop(250)
    assert crtp.notify_setpoint_stop(250) == _one(cf)


@settings(max_examples=40, deadline=None)
@given(p=st.tuples(floats, floats, floats), q=st.tuples(floats, floats, floats, floats))
def test_extpose_matches_cflib(p, q) -> None:
    cf = FakeCrazyflie()
    Localization(cf).send_extpose(p, q)
    assert crtp.extpose(p, q) == _one(cf)


def test_high_level_and_supervisor_match_cflib(cf: FakeCrazyflie) -> None:
    hl = HighLevelCommander(cf)
    hl.takeoff(1.0, 3.0)
    assert crtp.hl_takeoff(1.0, 3.0) == _one(cf)
    hl.takeoff(0.7, 2.5, yaw=None)
    assert crtp.hl_takeoff(0.7, 2.5, None) == _one(cf)
    hl.land(1.12, 3.0, yaw=0.4)
    assert crtp.hl_land(1.12, 3.0, 0.4) == _one(cf)
    hl.go_to(0.1, -0.2, 0.05, 1.5, 0.5, relative=True)
    assert crtp.hl_go_to(0.1, -0.2, 0.05, 1.5, 0.5, relative=True) == _one(cf)
    hl.stop()
    assert crtp.hl_stop() == _one(cf)
    sup = Supervisor(cf)
    sup.send_arming_request(True)
    assert crtp.supervisor_arm(True) == _one(cf)
    sup.send_arming_request(False)
    assert crtp.supervisor_arm(False) == _one(cf)
    sup.send_emergency_stop()
    assert crtp.supervisor_emergency_stop() == _one(cf)
    sup.send_emergency_stop_watchdog()
    assert crtp.supervisor_watchdog() == _one(cf)


def test_param_set_by_name_matches_cflib(cf: FakeCrazyflie) -> None:
    p = Param.__new__(Param)  # set_value_raw only needs .cf
    p.cf = cf
    p.set_value_raw("locSrv.extQuatStdDev", 0x06, 0.06)
    assert crtp.param_set_by_name("locSrv.extQuatStdDev", "float", 0.06) == _one(cf)
    p.set_value_raw("stabilizer.estimator", 0x08, 2)
    assert crtp.param_set_by_name("stabilizer.estimator", "uint8_t", 2) == _one(cf)


def _climb_z(data: bytes) -> tuple[float, float, float, float]:
    """(x, y, z, yaw°) of a generic-commander position setpoint."""
    port, _, payload = crtp.split(data)
    assert port == crtp.PORT_COMMANDER_GENERIC and payload[0] == crtp.TYPE_POSITION
    return struct.unpack("<ffff", payload[1:17])


def _state_reply(bits: int) -> bytes:
    """The supervisor's answer to a state request (what the firmware sends)."""
    payload = bytes((0x80 | crtp.SUP_GET_STATE_BITFIELD,)) + bits.to_bytes(2, "little")
    return crtp.packet(crtp.PORT_SUPERVISOR, 0, payload)


ARMED = _state_reply(crtp.SUP_BIT_ARMED | crtp.SUP_BIT_CAN_FLY)


def test_protocol_takeoff_is_streamed_and_never_arms_the_emergency_stop_watchdog() -> None:
    """TAKEOFF is a streamed climb (cflib's position setpoints at 50 Hz) from where the drone
    stands, on a smooth profile to the height, then a hold; nothing arms the 1 s emergency-stop
    watchdog, so the commander's own 0.5 s / 2 s watchdog covers every airborne phase."""
    proto = CrtpProtocol()
    proto.pose(np.array([0.3, -0.2, 0.04]), np.array([1.0, 0.0, 0.0, 0.0]), 0.0, 0.0)
    proto.receive(ARMED, 0.0)
    out = proto.action(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=2.0), 0.0)
    assert len(out) == 1 and _climb_z(out[0]) == pytest.approx((0.3, -0.2, 0.04, 0.0), abs=1e-6)
    assert proto.climbing and not [d for d in proto.poll(0.0) if d[0] >> 4 == 7]
    assert proto.next_deadline() == pytest.approx(0.02)  # the climb's next setpoint
    sent = [d for k in range(1, 151) for d in proto.poll(k * 0.02)]  # to 3.0 s
    assert crtp.supervisor_watchdog() not in sent
    zs = [_climb_z(d)[2] for d in sent if crtp.split(d)[0] == crtp.PORT_COMMANDER_GENERIC]
    assert len(zs) == 150  # one per 20 ms, on the grid
    assert all(b >= a for a, b in itertools.pairwise(zs))  # straight up, never back
    assert zs[49] == pytest.approx(0.52, abs=1e-6)  # half way at half time (t = 1.0 s)
    assert zs[99:] == pytest.approx([1.0] * 51, abs=1e-6)  # at the top from 2.0 s: a hold
    # no faster than the profile's peak: 35/16 · Δz / T
    assert max(b - a for a, b in itertools.pairwise(zs)) / 0.02 <= 35 / 16 * 0.96 / 2.0
    # the flight's own setpoint takes over; the climb streams nothing more
    proto.setpoint(Setpoint(SetpointKind.POSITION, position=np.array([0.3, -0.2, 1.0])), 3.0)
    assert not proto.climbing
    late = [d for k in range(151, 200) for d in proto.poll(k * 0.02)]
    assert not [d for d in late if crtp.split(d)[0] == crtp.PORT_COMMANDER_GENERIC]
    assert proto.action(RadioAction(ActionKind.EMERGENCY_STOP), 4.0) == [
        crtp.supervisor_emergency_stop()
    ]


def test_protocol_land_hands_over_to_high_level(cf: FakeCrazyflie) -> None:
    """LAND yields the stream's priority, then the on-board land (cflib's bytes); a land ends
    a streamed take-off under way; the supervisor state request runs at 20 Hz."""
    proto = CrtpProtocol()
    proto.pose(np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]), 0.0, 0.0)
    proto.action(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=3.0), 0.0)
    out = proto.action(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=2.0), 0.5)
    Commander(cf).send_notify_setpoint_stop(0)
    HighLevelCommander(cf).land(0.0, 2.0, yaw=0.0)
    assert out == cf.sent and not proto.climbing
    sent = [d for k in range(26, 129) for d in proto.poll(k * 0.02)]  # 0.52 .. 2.56 s
    # The hand-over again, 4 times in its 0.5 s (a lost one left the drone to its watchdog),
    # and nothing else on the commander ports: no streamed setpoint retakes the priority.
    commander = [d for d in sent if crtp.split(d)[0] in (crtp.PORT_COMMANDER_GENERIC,
                                                          crtp.PORT_SETPOINT_HL)]  # fmt: skip
    assert commander == out * 4
    assert 40 <= sent.count(crtp.supervisor_bitfield_request()) <= 42


def test_a_land_repeats_stop_when_the_flight_streams_again() -> None:
    """A setpoint (a relaunch) or another command ends the land's repeats at once."""
    for then in ("setpoint", "stop"):
        proto = CrtpProtocol()
        proto.pose(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0]), 0.0, 0.0)
        land = proto.action(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=2.0), 0.0)
        assert land[1] in proto.poll(0.1)  # repeated
        if then == "setpoint":
            proto.setpoint(
                Setpoint(SetpointKind.POSITION, position=np.array([0.0, 0.0, 1.0])), 0.15
            )
        else:
            proto.action(RadioAction(ActionKind.STOP_MOTORS), 0.15)
        later = [d for k in range(8, 40) for d in proto.poll(k * 0.025)]
        assert land[1] not in later, then


def test_an_arm_lost_on_the_way_is_asked_again_and_the_climb_waits_for_it() -> None:
    """30 % loss: the arm request (or its answer) may be lost. Until the supervisor's state
    says armed, the request goes again every 0.2 s and the streamed climb holds its start
    (a disarmed drone ignores setpoints); once armed, the climb starts from there."""
    proto = CrtpProtocol()
    proto.pose(np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]), 0.0, 0.0)
    proto.receive(_state_reply(crtp.SUP_BIT_CAN_FLY), 0.0)  # on the floor, disarmed
    arm = proto.action(RadioAction(ActionKind.ARM), 0.0)
    proto.action(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=2.0), 0.0)
    sent = [d for k in range(1, 50) for d in proto.poll(k * 0.02)]  # nothing answers: ~1 s
    assert sent.count(arm[0]) == 4  # at 0.2, 0.4, 0.6, 0.8 s
    zs = [_climb_z(d)[2] for d in sent if crtp.split(d)[0] == crtp.PORT_COMMANDER_GENERIC]
    assert zs and max(zs) == pytest.approx(0.0)  # held at the start
    proto.receive(ARMED, 1.0)  # it took
    later = [d for k in range(50, 150) for d in proto.poll(k * 0.02)]
    assert arm[0] not in later
    zs = [_climb_z(d)[2] for d in later if crtp.split(d)[0] == crtp.PORT_COMMANDER_GENERIC]
    assert zs[0] < 0.01 and zs[-1] == pytest.approx(1.0, abs=0.01)  # from the start, no step
    assert max(b - a for a, b in itertools.pairwise(zs)) / 0.02 <= 35 / 16 * 1.0 / 2.0
    assert not proto.take_refusals()


def test_an_arm_never_confirmed_is_a_refusal_after_2_s() -> None:
    proto = CrtpProtocol()
    proto.pose(np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0, 0.0]), 0.0, 0.0)
    proto.action(RadioAction(ActionKind.ARM), 0.0)
    for k in range(1, 110):
        proto.poll(k * 0.02)
    (refusal,) = proto.take_refusals()
    assert refusal.action is ActionKind.ARM and "did not confirm arming" in refusal.reason


def test_a_motor_stop_goes_again_until_the_drone_no_longer_flies() -> None:
    """A lost stop on a lossy link lets the drone fly on over a palm that moves away: the
    stop setpoint goes again every 50 ms until the supervisor's state says it stopped."""
    proto = CrtpProtocol()
    proto.receive(_state_reply(crtp.SUP_BIT_ARMED | crtp.SUP_BIT_FLYING), 0.0)
    assert proto.action(RadioAction(ActionKind.STOP_MOTORS), 0.0) == [
        crtp.hl_stop(),
        crtp.stop_setpoint(),
    ]
    sent = [d for k in range(1, 11) for d in proto.poll(k * 0.02)]  # 0.02 .. 0.2 s
    assert sent.count(crtp.stop_setpoint()) == 4  # at 0.05, 0.10, 0.15, 0.20 s
    proto.receive(_state_reply(crtp.SUP_BIT_ARMED), 0.21)  # it stopped
    later = [d for k in range(11, 60) for d in proto.poll(k * 0.02)]
    assert crtp.stop_setpoint() not in later
    # a relaunch from the palm cancels a stop still being sent
    proto.receive(_state_reply(crtp.SUP_BIT_ARMED | crtp.SUP_BIT_FLYING), 1.2)
    proto.action(RadioAction(ActionKind.STOP_MOTORS), 1.2)
    proto.action(RadioAction(ActionKind.ARM), 1.25)
    assert crtp.stop_setpoint() not in [d for k in range(63, 80) for d in proto.poll(k * 0.02)]


def test_takeoff_without_a_position_is_refused() -> None:
    with pytest.raises(CrtpError, match="position is unknown"):
        CrtpProtocol().action(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=2.0), 0.0)


def test_velocity_yaw_hold_turns_toward_the_requested_yaw() -> None:
    proto = CrtpProtocol()
    q_yaw0 = np.array([0.0, 0.0, 0.0, 1.0])
    proto.pose(np.zeros(3), q_yaw0, 0.0, 0.0)
    sp = Setpoint(SetpointKind.VELOCITY, velocity=np.array([0.2, 0.0, 0.0]), yaw_rad=0.3)
    (pkt,) = proto.setpoint(sp, 0.0)
    t, vx, _vy, _vz, rate = struct.unpack("<Bffff", pkt[1:])
    assert t == crtp.TYPE_VELOCITY_WORLD and vx == pytest.approx(0.2)
    assert rate == pytest.approx(math.degrees(crtp.YAW_HOLD_GAIN * 0.3), rel=1e-5)
    sp = Setpoint(SetpointKind.VELOCITY, yaw_rad=-3.0)  # clamped, and the short way round
    (pkt,) = proto.setpoint(sp, 0.0)
    assert struct.unpack("<Bffff", pkt[1:])[4] == pytest.approx(-90.0)


def test_pose_decimated_to_rate() -> None:
    proto = CrtpProtocol(pose_rate_hz=50.0)
    q = np.array([0.0, 0.0, 0.0, 1.0])
    sent = sum(len(proto.pose(np.zeros(3), q, t, t)) for t in np.arange(0, 1.0, 1 / 120))
    assert 49 <= sent <= 51


def test_bad_input_is_named() -> None:
    proto = CrtpProtocol()
    with pytest.raises(CrtpError, match="non-finite"):
        proto.setpoint(Setpoint(SetpointKind.POSITION, position=np.array([np.nan, 0, 0])), 0.0)
    with pytest.raises(CrtpError, match="payload"):
        crtp.packet(7, 0, bytes(31))
    proto.receive(b"", 0.0)
    proto.receive(bytes(40), 0.0)
    proto.receive(bytes((crtp.header(crtp.PORT_SUPERVISOR, 0), 0x8C)), 0.0)  # short reply
    assert proto.tel.counters["rx_bad"] == 2


def test_receive_supervisor_and_link_loss() -> None:
    proto = CrtpProtocol(link_timeout_s=0.5)
    bits = crtp.SUP_BIT_ARMED | crtp.SUP_BIT_FLYING
    reply = crtp.packet(crtp.PORT_SUPERVISOR, 0, bytes((0x8C,)) + bits.to_bytes(2, "little"))
    proto.receive(reply, 1.0)
    assert proto.tel.state == "flying" and proto.tel.connected
    proto.poll(1.4)
    assert proto.tel.connected
    proto.poll(1.6)
    assert not proto.tel.connected and proto.tel.state == "link lost"
    assert proto.tel.counters["link_losses"] == 1
    proto.receive(reply, 2.0)
    assert proto.tel.connected and proto.tel.state == "flying"


def test_hover_holds_the_point_where_it_began() -> None:
    proto = CrtpProtocol()
    q = np.array([0.0, 0.0, 0.0, 1.0])
    proto.pose(np.array([0.4, -0.1, 1.0]), q, 0.0, 0.0)
    (a,) = proto.setpoint(Setpoint(SetpointKind.HOVER), 0.0)  # bare HOVER, as the core sends
    proto.pose(np.array([0.5, -0.1, 0.9]), q, 0.1, 0.1)
    (b,) = proto.setpoint(Setpoint(SetpointKind.HOVER), 0.1)
    assert a == b == crtp.position_setpoint(0.4, -0.1, 1.0, 0.0)
    proto.setpoint(Setpoint(SetpointKind.VELOCITY), 0.2)  # leaving HOVER re-latches next time
    (c,) = proto.setpoint(Setpoint(SetpointKind.HOVER), 0.3)
    assert c == crtp.position_setpoint(0.5, -0.1, 0.9, 0.0)


def test_uplink_health_counts_supervisor_replies() -> None:
    """The log block keeps arriving, but the drone answers none of our supervisor requests:
    the link is lost after ack_timeout_s (the drone no longer hears us)."""
    proto = CrtpProtocol(link_timeout_s=0.5, ack_timeout_s=1.0)
    reply = crtp.packet(crtp.PORT_SUPERVISOR, 0, bytes((0x80 | crtp.SUP_GET_STATE_BITFIELD, 1, 0)))
    log_data = crtp.packet(
        crtp.PORT_LOG, crtp.LOG_CH_DATA, bytes((crtp.TELEMETRY_BLOCK_ID,)) + bytes(19)
    )
    for k in range(50):
        t = k * 0.02
        if crtp.supervisor_bitfield_request() in proto.poll(t):
            proto.receive(reply, t + 0.001)
        proto.receive(log_data, t)
    assert proto.tel.connected and proto.tel.state == "disarmed"
    assert proto.tel.counters["probes_acked"] >= 19
    for k in range(50, 110):
        t = k * 0.02
        proto.poll(t)
        proto.receive(log_data, t)
        if t < 1.95:
            assert proto.tel.connected, t
    assert not proto.tel.connected and proto.tel.state == "link lost"
    assert "answered none of our requests" in (proto.tel.last_error or "")
    proto.receive(reply, 2.3)
    assert proto.tel.connected and proto.tel.state == "disarmed"


def test_a_locked_drone_reports_locked() -> None:
    proto = CrtpProtocol()
    bits = crtp.SUP_BIT_LOCKED
    proto.receive(crtp.packet(crtp.PORT_SUPERVISOR, 0, bytes((0x8C, bits, 0))), 0.0)
    assert proto.tel.state == "locked"
