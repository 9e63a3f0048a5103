"""The sans-IO MAVLink backend protocol alone, its bytes decoded by an independent parser."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from falconryd.errors import BackendError
from falconryd.geometry import quat_from_yaw
from falconryd.radio import mavlink_codec
from falconryd.radio import mavlink_protocol as mp
from falconryd.radio.mavlink_codec import MavCodec, mavlink2, read_signing_key, signing_timestamp
from falconryd.radio.mavlink_protocol import MavlinkProtocol
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind

M = mavlink2


def decode(datagrams: list[bytes]) -> list:
    """Decode with a fresh, independent pymavlink parser (not the protocol's own)."""
    parser = M.MAVLink(None)
    out = []
    for d in datagrams:
        out += parser.parse_buffer(d) or []
    return out


def vehicle_packet(msg, seq_codec: MavCodec | None = None) -> bytes:
    return (seq_codec or MavCodec(1, 1)).pack(msg, 0.0)


def test_position_setpoint_is_ned_with_velocity_feed_forward_and_yaw() -> None:
    proto = MavlinkProtocol()
    sp = Setpoint(
        SetpointKind.POSITION,
        position=np.array([1.0, 2.0, 3.0]),
        velocity=np.array([0.1, 0.2, 0.3]),
        yaw_rad=0.0,  # facing +X = east
    )
    (m,) = decode(proto.setpoint(sp, 1.0))
    assert m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert m.coordinate_frame == M.MAV_FRAME_LOCAL_NED and m.type_mask == 0x09C0
    assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -3.0))
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.2, 0.1, -0.3))
    assert m.yaw == pytest.approx(math.pi / 2)  # east is 90° from north
    assert (m.target_system, m.target_component) == (1, 1)


def test_velocity_and_hover_setpoints() -> None:
    proto = MavlinkProtocol()
    (v,) = decode(
        proto.setpoint(Setpoint(SetpointKind.VELOCITY, velocity=np.array([0, 1.0, 0])), 0)
    )
    assert v.type_mask == 0x09C7 and (v.vx, v.vy, v.vz) == pytest.approx((1.0, 0.0, 0.0))
    lpn = M.MAVLink_local_position_ned_message(0, 0.5, 0.25, -1.0, 0, 0, 0)
    proto.receive(vehicle_packet(lpn), 0.1)
    np.testing.assert_allclose(proto.tel.position, [0.25, 0.5, 1.0])
    (h,) = decode(proto.setpoint(Setpoint(SetpointKind.HOVER), 0.2))
    assert h.type_mask == 0x09F8 and (h.x, h.y, h.z) == pytest.approx((0.5, 0.25, -1.0))
    with pytest.raises(BackendError, match="non-finite"):
        proto.setpoint(Setpoint(SetpointKind.POSITION, position=np.array([0, math.nan, 0])), 0.3)


def test_offboard_is_requested_only_after_setpoints_stream() -> None:
    proto = MavlinkProtocol()
    sp = Setpoint(SetpointKind.POSITION, position=np.array([0, 0, 1.0]))
    kinds = []
    for k in range(10):
        kinds.append([m.get_type() for m in decode(proto.setpoint(sp, k * 0.05))])
    first = next(i for i, ks in enumerate(kinds) if "COMMAND_LONG" in ks)
    assert first >= mp.OFFBOARD_MIN_SETPOINTS - 1 and first * 0.05 >= mp.OFFBOARD_MIN_STREAM_S
    cmds = [m for ks in kinds for m in ks if m == "COMMAND_LONG"]
    assert len(cmds) == 1  # one request in flight at a time


@pytest.mark.parametrize(("mocap_hz", "rate_hz"), [(120.0, 50.0), (100.0, 50.0), (120.0, 40.0)])
def test_pose_decimation_holds_the_rate_under_arrival_jitter(mocap_hz: float, rate_hz: float):
    rng = np.random.default_rng(3)
    proto = MavlinkProtocol(pose_rate_hz=rate_hz)
    times = []
    for k in range(int(10 * mocap_hz)):  # 10 s of frames 0-3 ms late, due times amid the jitter
        now = k / mocap_hz + (0.0015 if k == 0 else rng.uniform(0.0, 0.003))
        if proto.pose(np.zeros(3), quat_from_yaw(0.0), now, now):
            times.append(now)
    assert abs(len(times) - 10 * rate_hz) <= 2
    assert min(np.diff(times)) >= 0.5 / rate_hz  # never a burst


def test_pose_decimated_to_the_configured_rate_with_capture_time() -> None:
    proto = MavlinkProtocol(pose_rate_hz=50.0)
    sent = []
    for k in range(240):  # 120 Hz mocap for 2 s
        t = k / 120.0
        sent += proto.pose(np.array([1.0, 2.0, 3.0]), quat_from_yaw(0.0), t - 0.004, t)
    msgs = decode(sent)
    assert 99 <= len(msgs) <= 101
    m = msgs[0]
    assert m.get_type() == "ODOMETRY" and m.time_usec == 0  # captured at t=-0.004 → clamped
    assert msgs[10].time_usec > 0
    assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -3.0))
    assert m.estimator_type == M.MAV_ESTIMATOR_TYPE_MOCAP
    assert m.pose_covariance[0] == pytest.approx(0.01**2)


def test_command_retries_then_times_out_with_a_named_error() -> None:
    results = []
    proto = MavlinkProtocol(on_command_result=lambda c, r: results.append((c, r)))
    first = decode(proto.action(RadioAction(ActionKind.ARM), 0.0))
    assert first[0].command == M.MAV_CMD_COMPONENT_ARM_DISARM and first[0].param1 == 1.0
    resent = []
    for k in range(1, 200):
        resent += [m for m in decode(proto.poll(k * 0.01)) if m.get_type() == "COMMAND_LONG"]
    assert [m.confirmation for m in resent] == [1, 2, 3]
    assert results == [(M.MAV_CMD_COMPONENT_ARM_DISARM, None)]
    assert "MAV_CMD_COMPONENT_ARM_DISARM" in proto.tel.last_error
    assert proto.pending() == []


def _retries_until_given_up(proto: MavlinkProtocol, send, lossy: bool) -> list:
    """`send(now)` at 0, then poll at 100 Hz for 4 s with a vehicle that never acknowledges
    it but, when `lossy`, is heard and answers half of the probes (30 % loss each way)."""
    if isinstance(send, RadioAction):
        action = send
        send = lambda now: proto.action(action, now)  # noqa: E731
    sent = decode(send(0.0))
    vehicle = MavCodec(1, 1)
    for k in range(1, 400):
        now = k * 0.01
        out = decode(proto.poll(now))
        sent += [m for m in out if m.get_type() == "COMMAND_LONG"]
        if lossy:
            hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 3, 3)
            proto.receive(vehicle.pack(hb, now), now)
            for m in out:
                if m.get_type() == "TIMESYNC" and k % 20 < 10:  # every other second answered
                    proto.receive(vehicle.pack(M.MAVLink_timesync_message(1, m.ts1), now), now)
    return [m for m in sent if m.get_type() == "COMMAND_LONG"]


def test_on_a_lossy_link_a_flight_command_is_resent_within_its_budget() -> None:
    results: list = []
    proto = MavlinkProtocol(on_command_result=lambda c, r: results.append((c, r)))
    arms = _retries_until_given_up(proto, RadioAction(ActionKind.ARM), lossy=True)
    assert proto.lossy(3.99) and 0.3 < (proto.tel.ack_quality or 0) < 0.9
    # every 0.25 s until 2.5 s after the first send: 10 sends, then one named refusal
    assert len(arms) == round(mp.COMMAND_BUDGET_S / mp.COMMAND_TIMEOUT_S)
    assert [m.confirmation for m in arms] == list(range(len(arms)))
    assert results == [(M.MAV_CMD_COMPONENT_ARM_DISARM, None)]
    (refusal,) = proto.take_refusals()
    assert refusal.action is ActionKind.ARM and "after 10 tries in 2.5 s" in refusal.reason


def test_a_silent_vehicle_or_a_mode_request_gets_four_tries_only() -> None:
    # A vehicle not heard at all is no lossy link: four tries (1 s), as before.
    arms = _retries_until_given_up(MavlinkProtocol(), RadioAction(ActionKind.ARM), lossy=False)
    assert len(arms) == mp.COMMAND_RETRIES
    # Nor is a command that carries no flight action resent beyond four on a lossy link (it
    # would hold the queue, and a LAND behind it, longer).
    proto = MavlinkProtocol()
    mode = lambda now: proto._command(now, M.MAV_CMD_DO_SET_MODE, 1.0, 6.0)  # noqa: E731
    sent = _retries_until_given_up(proto, mode, lossy=True)
    assert proto.lossy(3.99) and len(sent) == mp.COMMAND_RETRIES


@pytest.mark.parametrize("answer", [None, M.MAV_RESULT_DENIED])
def test_a_takeoff_never_goes_out_after_its_arm_failed(answer) -> None:
    # Seen in lockstep at 30 % loss: five ARMs reached PX4 (armed), no ACK came back; the
    # daemon gave the flight up and landed it, and then the queued NAV_TAKEOFF went out and
    # PX4 climbed — until the daemon's kill 0.5 s later.
    results: list = []
    proto = MavlinkProtocol(on_command_result=lambda c, r: results.append((c, r)))
    lpn = M.MAVLink_local_position_ned_message(0, 0.0, 0.0, 0.0, 0, 0, 0)
    proto.receive(vehicle_packet(lpn), 0.0)
    sent = decode(proto.action(RadioAction(ActionKind.ARM), 0.0))
    sent += decode(proto.action(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=3.0), 0.0))
    assert [m.get_type() for m in sent] == ["COMMAND_LONG"]  # the take-off waits behind it
    if answer is not None:
        ack = M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, answer)
        proto.receive(vehicle_packet(ack), 0.1)
    sent += [m for k in range(1, 300) for m in decode(proto.poll(k * 0.01))]
    assert [m.command for m in sent if m.get_type() == "COMMAND_LONG"] == [
        M.MAV_CMD_COMPONENT_ARM_DISARM
    ] * (1 if answer is not None else mp.COMMAND_RETRIES)
    assert not [m for m in sent if m.get_type() == "PARAM_SET"]
    assert results == [(M.MAV_CMD_COMPONENT_ARM_DISARM, answer), (M.MAV_CMD_NAV_TAKEOFF, None)]
    assert proto.pending() == [] and proto.counters["commands_cancelled"] == 2


def test_an_arm_whose_acks_were_lost_is_confirmed_by_the_heartbeat() -> None:
    results: list = []
    proto = MavlinkProtocol(on_command_result=lambda c, r: results.append((c, r)))
    proto.action(RadioAction(ActionKind.ARM), 0.0)
    proto.action(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=3.0), 0.0)
    armed = M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, M.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4, 3
    )
    proto.receive(vehicle_packet(armed), 0.3)  # no COMMAND_ACK ever came
    assert results == [(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED)]
    assert proto.counters["acks_from_heartbeat"] == 1 and proto.pending() == ["MAV_CMD_NAV_LAND"]
    # the LAND behind it goes out; a HEARTBEAT that shows AUTO.LAND confirms it too
    assert [m.command for m in decode(proto.poll(0.3)) if m.get_type() == "COMMAND_LONG"] == [
        M.MAV_CMD_NAV_LAND
    ]
    main, sub = mavlink_codec.PX4_MAIN_AUTO, mavlink_codec.PX4_SUB_AUTO_LAND
    landing = M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, M.MAV_MODE_FLAG_SAFETY_ARMED,
        mavlink_codec.px4_custom_mode(main, sub), 4, 3,
    )  # fmt: skip
    proto.receive(vehicle_packet(landing), 0.5)
    assert results[-1] == (M.MAV_CMD_NAV_LAND, M.MAV_RESULT_ACCEPTED)
    assert proto.pending() == [] and not proto.tel.land_unconfirmed


@pytest.mark.parametrize("sent_at", [15.9, 0.1, 1.7, 3.3, 7.05])
def test_polled_at_its_own_deadline_the_protocol_moves_it(sent_at: float) -> None:
    # 15.9 + 0.25 is 16.15 exactly, while 16.15 − 15.9 < 0.25 in floating point: the retry
    # was due by next_deadline() and not by poll(), so the deadline never moved — lockstep
    # stopped ("station deadline did not advance", radio_degraded MAVLink seed 5), and the
    # daemon's timer would have spun on it.
    proto = MavlinkProtocol()
    proto.action(RadioAction(ActionKind.DISARM), sent_at)
    now = sent_at
    for _ in range(100):  # heartbeats, probes, the retries and the timeout, each at its instant
        now = max(proto.next_deadline(), now)
        proto.poll(now)
        assert proto.next_deadline() > now, (now, proto.pending())
    assert proto.pending() == [] and proto.counters["commands_timed_out"] == 1


def test_ack_stops_the_retries() -> None:
    results = []
    proto = MavlinkProtocol(on_command_result=lambda c, r: results.append((c, r)))
    proto.action(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=2.0), 0.0)
    ack = M.MAVLink_command_ack_message(M.MAV_CMD_NAV_LAND, M.MAV_RESULT_DENIED)
    proto.receive(vehicle_packet(ack), 0.1)
    assert results == [(M.MAV_CMD_NAV_LAND, M.MAV_RESULT_DENIED)]
    later = [m for k in range(1, 100) for m in decode(proto.poll(k * 0.01))]
    assert not any(m.get_type() == "COMMAND_LONG" for m in later)
    assert "MAV_RESULT_DENIED" in proto.tel.last_error


def test_a_land_is_unconfirmed_until_the_vehicle_acknowledges_it() -> None:
    # What the land watch waits for: the LAND queued behind its MPC_LAND_SPEED write, then
    # in flight, is not the vehicle's yet; its COMMAND_ACK (or giving up on it) ends that.
    proto = MavlinkProtocol()
    lpn = M.MAVLink_local_position_ned_message(0, 0.0, 0.0, -1.0, 0, 0, 0)
    proto.receive(vehicle_packet(lpn), 0.0)
    assert not proto.tel.land_unconfirmed
    (param,) = decode(proto.action(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=3.0), 0.1))
    assert param.get_type() == "PARAM_SET" and proto.tel.land_unconfirmed
    echo = M.MAVLink_param_value_message(b"MPC_LAND_SPEED", param.param_value, 9, 1, 0)
    proto.receive(vehicle_packet(echo), 0.2)
    assert proto.tel.land_unconfirmed  # the parameter is in, the LAND not yet
    (land,) = [m for m in decode(proto.poll(0.2)) if m.get_type() == "COMMAND_LONG"]
    assert land.command == M.MAV_CMD_NAV_LAND and proto.tel.land_unconfirmed
    ack = M.MAVLink_command_ack_message(M.MAV_CMD_NAV_LAND, M.MAV_RESULT_ACCEPTED)
    proto.receive(vehicle_packet(ack), 0.3)
    assert not proto.tel.land_unconfirmed
    proto.action(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=3.0), 1.0)
    for k in range(1, 300):  # never acknowledged: unconfirmed until the protocol gives up
        proto.poll(1.0 + k * 0.01)
    assert not proto.tel.land_unconfirmed and proto.pending() == []


def test_refusals_are_typed_records_commands_and_parameters() -> None:
    """A DENIED land, an ARM never acknowledged and a PARAM_SET never echoed: each one typed
    record (what was asked, the action it carried, the vehicle's answer or None)."""
    proto = MavlinkProtocol()
    proto.tel.position = np.array([0.0, 0.0, 1.0])
    proto.action(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=2.0), 0.0)  # +PARAM_SET
    for k in range(1, 106):  # the PARAM_SET (first in line) is never echoed; then the LAND goes
        proto.poll(k * 0.01)
    assert proto.pending() == ["MAV_CMD_NAV_LAND"]
    ack = M.MAVLink_command_ack_message(M.MAV_CMD_NAV_LAND, M.MAV_RESULT_DENIED)
    proto.receive(vehicle_packet(ack), 1.1)
    proto.action(RadioAction(ActionKind.ARM), 2.0)
    for k in range(1, 200):
        proto.poll(2.0 + k * 0.01)
    got = proto.take_refusals()
    assert proto.take_refusals() == []  # taken once
    by = {r.request: r for r in got}
    assert len(got) == 3 and set(by) == {
        "MAV_CMD_NAV_LAND",
        "PARAM_SET MPC_LAND_SPEED",
        "MAV_CMD_COMPONENT_ARM_DISARM",
    }
    land, param, arm = (
        by["MAV_CMD_NAV_LAND"],
        by["PARAM_SET MPC_LAND_SPEED"],
        by["MAV_CMD_COMPONENT_ARM_DISARM"],
    )
    assert land.action is ActionKind.LAND and land.result == "MAV_RESULT_DENIED" and land.t == 1.1
    assert param.action is None and param.result is None and "no acknowledgement" in param.reason
    assert arm.action is ActionKind.ARM and arm.result is None and arm.t > 2.0
    assert arm.as_dict()["kind"] == "vehicle_refused" and arm.as_dict()["action"] == "arm"


def test_heartbeat_1hz_and_link_loss_after_timeout() -> None:
    proto = MavlinkProtocol(link_timeout_s=0.5)
    beats = [m for k in range(300) for m in decode(proto.poll(k * 0.01))]
    assert sum(m.get_type() == "HEARTBEAT" for m in beats) == 3  # t = 0, 1, 2
    hb = M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0x81, 6 << 16, M.MAV_STATE_ACTIVE, 3
    )
    proto.receive(vehicle_packet(hb), 3.0)
    assert proto.tel.connected and proto.armed and proto.mode == "OFFBOARD"
    proto.poll(3.49)
    assert proto.tel.connected
    proto.poll(3.5)
    assert not proto.tel.connected and proto.tel.state == "lost"
    assert proto.counters["link_losses"] == 1 and "link lost" in proto.tel.last_error


def test_link_quality_counts_lost_sequence_numbers() -> None:
    proto = MavlinkProtocol()
    codec = MavCodec(1, 1)
    hb = M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
    for k in range(20):
        d = codec.pack(hb, 0.0)
        if k % 4 != 3:  # every fourth packet lost on the way
            proto.receive(d, k * 0.01)
    assert proto.counters["rx_lost_packets"] == 4
    assert 0.6 < proto.tel.link_quality < 0.9


def test_packets_from_another_system_and_garbage_are_ignored() -> None:
    proto = MavlinkProtocol()
    lpn = M.MAVLink_local_position_ned_message(0, 9.0, 9.0, -9.0, 0, 0, 0)
    proto.receive(MavCodec(7, 1).pack(lpn, 0.0), 0.0)
    proto.receive(b"\xfd\x09garbage", 0.0)
    assert proto.tel.position is None and proto.tel.last_rx_s is None
    assert proto.counters["rx_other_system"] == 1


def test_signing_key_file(tmp_path) -> None:
    good = tmp_path / "key"
    good.write_text(bytes(range(32)).hex() + "\n")
    assert read_signing_key(good) == bytes(range(32))
    short = tmp_path / "short"
    short.write_text("abcd")
    with pytest.raises(BackendError, match=r"short.*64 hex digits"):
        read_signing_key(short)
    with pytest.raises(BackendError, match="missing"):
        read_signing_key(tmp_path / "missing")


def test_signing_timestamp_units() -> None:
    assert signing_timestamp(1420070400.0 + 1.0) == 100_000  # 10 µs ticks since 2015


@settings(max_examples=40, deadline=None)
@given(cuts=st.lists(st.integers(0, 400), max_size=12))
def test_serial_byte_stream_is_reassembled_across_chunks(cuts: list[int]) -> None:
    """mavlink+serial: packets split anywhere between reads still decode, none lost."""
    vehicle = MavCodec(1, 1)
    msgs = [M.MAVLink_local_position_ned_message(k, 0.1 * k, 0, -1.0, 0, 0, 0) for k in range(6)]
    stream = b"".join(vehicle.pack(m, 0.0) for m in msgs)
    proto = MavlinkProtocol(stream=True)
    edges = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    for a, b in itertools.pairwise(edges):
        proto.receive(stream[a:b], 0.0)
    assert proto.counters["rx_local_position_ned"] == 6
    assert proto.tel.position[1] == pytest.approx(0.5)


def test_commands_go_one_at_a_time_in_order_and_estop_jumps_the_queue() -> None:
    results = []
    proto = MavlinkProtocol(on_command_result=lambda c, r: results.append((c, r)))
    first = decode(proto.action(RadioAction(ActionKind.ARM), 0.0))
    held = proto.action(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=3.0), 0.0)
    assert [m.command for m in first] == [M.MAV_CMD_COMPONENT_ARM_DISARM] and held == []
    assert proto.pending() == [
        "MAV_CMD_COMPONENT_ARM_DISARM",
        "PARAM_SET MPC_TKO_SPEED",
        "MAV_CMD_NAV_TAKEOFF",
    ]
    ack = M.MAVLink_command_ack_message(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED)
    proto.receive(vehicle_packet(ack), 0.05)
    (param,) = [
        m for m in decode(proto.poll(0.06)) if m.get_type() not in ("HEARTBEAT", "TIMESYNC")
    ]
    assert param.get_type() == "PARAM_SET" and param.param_id == "MPC_TKO_SPEED"
    stop = decode(proto.emergency_stop(0.07))  # not behind the PARAM_SET still in flight
    assert [m.command for m in stop] == [M.MAV_CMD_DO_FLIGHTTERMINATION]
    assert (M.MAV_CMD_NAV_TAKEOFF, None) in results  # dropped from the queue, its waiter told
    assert "MAV_CMD_NAV_TAKEOFF" not in proto.pending()


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_sender() -> None:
    """pymavlink alone records the timestamp before checking the signature; we check first."""
    key = bytes(range(32))
    vehicle = MavCodec(1, 1, signing_key=key, unix_offset_s=1.7e9)
    genuine = MavCodec(255, 190, signing_key=key, unix_offset_s=1.7e9)
    forger = MavCodec(255, 190, signing_key=bytes(32), unix_offset_s=1.7e9 + 3600.0)
    cmd = M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert len(vehicle.parse(genuine.pack(cmd, 1.0))) == 1
    assert vehicle.parse(forger.pack(cmd, 1.0)) == []  # wrong key, an hour ahead
    assert len(vehicle.parse(genuine.pack(cmd, 1.1))) == 1
    replay = genuine.pack(cmd, 1.2)
    assert len(vehicle.parse(replay)) == 1
    assert vehicle.parse(replay) == []
    assert vehicle.errors["bad signature"] == 2


def test_link_health_counts_the_vehicles_answers_not_only_what_arrives() -> None:
    """Heartbeats keep coming, but the vehicle stops answering our TIMESYNC probes (the
    uplink died): the link is lost after ack_timeout_s, and back with the next answer."""
    proto = MavlinkProtocol(link_timeout_s=0.5, ack_timeout_s=1.0)
    hb = M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0x81, 6 << 16, M.MAV_STATE_ACTIVE, 3
    )

    def answer(probes: list, now: float) -> None:
        for m in probes:
            if m.get_type() == "TIMESYNC":
                reply = M.MAVLink_timesync_message(int(now * 1e9) + 7, m.ts1)
                proto.receive(vehicle_packet(reply), now)

    for k in range(100):  # 1 s of a healthy link: every probe answered
        t = k * 0.01
        answer(decode(proto.poll(t)), t)
        proto.receive(vehicle_packet(hb), t)
    assert proto.tel.connected and proto.counters["probes_acked"] >= 9
    assert proto.tel.ack_quality and proto.tel.ack_quality > 0.9
    for k in range(100, 250):  # the uplink dies: heartbeats still arrive, no answers
        t = k * 0.01
        proto.poll(t)
        proto.receive(vehicle_packet(hb), t)
        if t < 1.85:  # the last answer came at 0.9 s
            assert proto.tel.connected, t
    assert not proto.tel.connected and proto.tel.state == "lost"
    assert "answered none of our requests" in proto.tel.last_error
    assert proto.tel.ack_quality < 0.5
    answer(decode(proto.poll(2.6)), 2.6)
    proto.receive(vehicle_packet(hb), 2.6)
    assert proto.tel.connected


def test_a_terminated_vehicle_reports_so() -> None:
    proto = MavlinkProtocol()
    hb = M.MAVLink_heartbeat_message(
        M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0x01, 0, M.MAV_STATE_FLIGHT_TERMINATION, 3
    )
    proto.receive(vehicle_packet(hb), 0.0)
    assert proto.tel.state == "terminated"


class _Sink:
    def __init__(self) -> None:
        self.out: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.out.append(bytes(data))


_RANGES = {
    "int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1),
}  # fmt: skip


def _random_message(cls: type, rng: np.random.Generator) -> object:
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # type: ignore[attr-defined]

    def value(kind: str) -> float | int:
        if rng.random() < 0.3:
            return 0  # zeros, trailing ones too: MAVLink 2 trims them
        if kind in ("float", "double"):
            return float(rng.normal(0.0, 100.0))
        lo, hi = _RANGES[kind]
        return int(rng.integers(lo, hi, endpoint=True, dtype=np.int64 if lo < 0 else np.uint64))

    args = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):  # type: ignore[attr-defined]
        n = lengths[name]
        args.append([value(kind) for _ in range(n)] if n else value(kind))
    return cls(*args)


def test_the_codecs_own_packing_is_pymavlinks_byte_for_byte() -> None:
    """Every message without string fields, packed unsigned by MavCodec and by pymavlink's own
    `send` (the reference), over sequence numbers that wrap: the same bytes."""
    classes = sorted(
        (c for c in vars(M).values()
         if isinstance(c, type) and issubclass(c, M.MAVLink_message) and "pack" in vars(c)
         and c is not M.MAVLink_message),
        key=lambda c: c.id,
    )  # fmt: skip
    rng = np.random.default_rng(16)
    codec, sink = MavCodec(7, 42), _Sink()
    reference = M.MAVLink(sink, 7, 42)
    fast = 0
    for _ in range(2):
        for cls in classes:
            if "char" in cls.fieldtypes:
                continue
            msg = _random_message(cls, rng)
            reference.send(msg)
            assert codec.pack(msg, 0.0) == sink.out[-1], cls.msgname
            assert mavlink_codec._layout(cls) is not None  # packed by the codec itself
            fast += 1
    assert fast > 300 and codec.mav.seq == reference.seq
    assert decode([codec.pack(M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), 0.0)])
