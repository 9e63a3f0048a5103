"""The Station on its own: the one tick rate, the gate on actions, estop first, SIGTERM."""

from __future__ import annotations

import math

import pytest

from falconryd.config import Config, replace
from falconryd.errors import ConfigError
from falconryd.events import (
    ActionSent,
    CommandHandled,
    SafetyIntervention,
    ShutdownBegun,
    VehicleRefused,
)
from falconryd.fsm.flight import FlightState
from falconryd.radio.base import BACKENDS_BY_NAME, Lane
from falconryd.setpoint import ActionKind, RadioAction
from falconryd.station import Dest, Source, Station


def station(**changes: object) -> Station:
    return Station(replace(Config(), **changes), BACKENDS_BY_NAME["crazyradio"])


def test_one_tick_rate_or_a_named_error() -> None:
    assert station().tick_period_s == pytest.approx(0.1)
    assert station(**{"daemon.tick_hz": 20, "planner.dt_s": 0.05}).tick_period_s == 0.05
    with pytest.raises(ConfigError, match=r"daemon.tick_hz 20 disagrees with planner.dt_s 0.1"):
        station(**{"daemon.tick_hz": 20})


def test_timer_before_and_after_start() -> None:
    st = station()
    assert st.next_deadline() == math.inf
    out = st.start(5.0)
    assert [d.dest for d in out.datagrams] == [Dest.MOCAP]  # NatNet CONNECT
    assert st.next_deadline() <= 5.0  # the tick and the stream start now
    st.handle_deadline(5.0)
    assert st.tick is not None and st.tick.ticks == 1
    assert st.next_deadline() > 5.0


def test_estop_goes_out_first_and_urgent() -> None:
    st = station()
    st.start(0.0)
    out = st.command("estop", 0.1)
    assert out.reply is not None and out.reply["ok"] and out.reply["sent"] is True
    assert out.datagrams and all(d.lane is Lane.URGENT for d in out.datagrams)
    assert out.reply["state"] == "estop"
    assert any(isinstance(r, CommandHandled) for r in out.records)


def test_unknown_and_refused_commands_are_replies_not_errors() -> None:
    st = station()
    st.start(0.0)
    assert st.command("fly", 0.0).reply == {
        "ok": False, "command": "fly", "state": "idle", "prev": "idle",
        "error": "refusing 'fly': unknown command 'fly'",
    }  # fmt: skip
    st.shutdown("SIGTERM", 0.1)
    reply = st.command("start", 0.2).reply
    assert reply is not None and not reply["ok"] and "stopping (SIGTERM)" in reply["error"]


def test_the_gate_sees_every_action() -> None:
    st = station(**{"safety.fence.max_m": (3.0, 3.0, 1.0), "flight.takeoff_height_m": 0.8})
    st.start(0.0)
    out = st.shutdown("SIGTERM", 0.0)  # nothing flies: nothing to send, the reason recorded
    assert not out.datagrams and isinstance(out.records[0], ShutdownBegun)
    # An action that moves the drone is kept inside the fence, and the change is named.
    a, notes = st.gate.action(RadioAction(ActionKind.TAKEOFF, height_m=2.0, duration_s=1), 0.0)
    assert a.height_m == pytest.approx(0.95) and isinstance(notes[0], SafetyIntervention)
    land = RadioAction(ActionKind.LAND, height_m=0.0, duration_s=1.0)
    assert st.gate.action(land, 0.0) == (land, [])  # making it safer always passes
    before = st.gate.actions_seen
    st2 = station()
    st2.start(0.0)
    fl = st2.final_land(0.0)
    assert fl.datagrams == [] and before >= 2  # on the ground: no last land to send
    st2.core.pilot.fsm.state = FlightState.STAY  # as if airborne: the forced exit lands it
    fl = st2.final_land(1.0)
    sent = [r for r in fl.records if isinstance(r, ActionSent)]
    assert sent and sent[0].action.kind is ActionKind.LAND and st2.gate.actions_seen == 1


def test_a_refusal_is_recorded_and_fails_the_action_it_carried() -> None:
    """MAVLink: the vehicle denies TAKEOFF (a fault: the Pilot lands) and a mode change (only
    recorded); both come out of the Station as typed records."""
    st = Station(Config(), BACKENDS_BY_NAME["mavlink"])
    st.start(0.0)
    st.core.pilot.fsm.state = FlightState.TAKEOFF  # as if taking off
    proto = st.protocol
    proto.action(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=0.0), 0.0)
    from falconryd.radio.mavlink_codec import MavCodec, mavlink2

    vehicle = MavCodec(1, 1)
    for cmd in (mavlink2.MAV_CMD_NAV_TAKEOFF, mavlink2.MAV_CMD_DO_SET_MODE):
        if cmd == mavlink2.MAV_CMD_DO_SET_MODE:
            proto._command(0.1, cmd, 1.0)  # an OFFBOARD request of the stream
        ack = mavlink2.MAVLink_command_ack_message(cmd, mavlink2.MAV_RESULT_DENIED)
        st.datagram_received(Source.RADIO, vehicle.pack(ack, 0.1), 0.1)
    out = st.handle_deadline(0.1)
    refused = [r for r in out.records if isinstance(r, VehicleRefused)]
    assert [(r.request, r.action) for r in refused] == [
        ("MAV_CMD_NAV_TAKEOFF", ActionKind.TAKEOFF),
        ("MAV_CMD_DO_SET_MODE", None),
    ]
    faults = [r for r in out.records if isinstance(r, SafetyIntervention)]
    assert [f.intervention for f in faults[:1]] == ["command_failed"]
    assert "MAV_CMD_NAV_TAKEOFF: MAV_RESULT_DENIED" in faults[0].reason
    # A failed takeoff lands, never "airborne"; the vehicle says it rests: down, halted at once.
    assert st.state is FlightState.HALTED and st.core.pilot.status()["needs_reset"]
