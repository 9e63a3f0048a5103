"""Core: body resolution, pose forwarding, ticks, commands, shutdown, status, records."""

from __future__ import annotations

import numpy as np
import pytest

from falconryd.config import Config, replace
from falconryd.core import Core, resolve_body
from falconryd.flightlog.reader import load_log
from falconryd.flightlog.recorder import Recorder
from falconryd.flightlog.records import RecordWriter
from falconryd.scene import MocapFrame, RigidBodySample
from falconryd.setpoint import ActionKind, Telemetry

Q = np.array([0.0, 0.0, 0.0, 1.0])


def frame(k: int, t: float, *, drone_valid: bool = True, with_drone: bool = True) -> MocapFrame:
    bodies = [
        RigidBodySample(3, np.array([0.0, 0.0, 1.3]), Q),  # chest
        RigidBodySample(2, np.array([0.5, 0.0, 1.1]), Q),  # palm, arm stretched
    ]
    if with_drone:
        bodies.append(RigidBodySample(1, np.array([2.0, 0.0, 0.0]), Q, 0.0, drone_valid))
    return MocapFrame(k, t, t, tuple(bodies))


def telemetry(now: float) -> Telemetry:
    return Telemetry(connected=True, last_rx_s=now, state="disarmed", battery_v=4.0)


def feed(core: Core, t0: float, t1: float, hz: float = 120.0, **kw) -> list:
    out = []
    n0 = round(t0 * hz)
    for k in range(n0, round(t1 * hz)):
        out.append(core.on_frame(frame(k, k / hz, **kw)).pose)
    return out


def test_resolve_body():
    names = {"flapper": 7, "hand": 2}
    assert resolve_body(5, names) == 5
    assert resolve_body("12", names) == 12
    assert resolve_body("flapper", names) == 7
    assert resolve_body("chest", names) is None


def test_body_names_from_modeldef():
    core = Core(Config())
    assert core.role_ids == {}  # default refs are names: unknown until MODELDEF
    core.set_body_names({"flapper": 1, "hand": 2})
    assert core.role_ids == {"drone": 1, "palm": 2}
    assert core.unresolved == ["chest='chest'"]
    core.set_body_names({"flapper": 1, "hand": 2, "chest": 3})
    assert core.role_ids == {"drone": 1, "palm": 2, "chest": 3} and core.unresolved == []


def test_numeric_refs_need_no_modeldef():
    cfg = replace(Config(), **{"mocap.bodies.drone": 1, "mocap.bodies.palm": 2})
    cfg = replace(cfg, **{"mocap.bodies.chest": "3"})
    assert Core(cfg).role_ids == {"drone": 1, "palm": 2, "chest": 3}


def test_every_valid_drone_frame_is_offered_for_forwarding():
    # The radio protocol decimates the pose (once, in ticker.Decimator); Core does not.
    core = Core(Config())
    core.set_body_names({"flapper": 1, "hand": 2, "chest": 3})
    frames = feed(core, 0.0, 2.0)
    poses = [p for p in frames if p is not None]
    assert len(poses) == len(frames) > 0
    p, q, _ = poses[0]
    assert np.allclose(p, [2.0, 0.0, 0.0]) and np.allclose(q, Q)


def test_lost_or_missing_drone_is_never_forwarded():
    core = Core(Config())
    core.set_body_names({"flapper": 1, "hand": 2, "chest": 3})
    assert all(p is None for p in feed(core, 0.0, 0.5, drone_valid=False))
    assert all(p is None for p in feed(core, 0.5, 1.0, with_drone=False))
    assert any(p is not None for p in feed(core, 1.0, 1.2))


def test_commands_ticks_and_shutdown():
    core = Core(Config())
    core.set_body_names({"flapper": 1, "hand": 2, "chest": 3})
    feed(core, 0.0, 1.0)
    assert core.on_tick(1.0, telemetry(1.0)).actions == []
    bad = core.command("land", 1.0)
    assert bad.ok is False and bad.state == "idle"
    assert (bad.error or "").startswith("cannot land now: the drone is on the ground")
    rec0, out0 = core.shutdown(1.0)
    assert rec0 is None and out0.actions == []  # nothing flies
    ok = core.command("start", 1.05)
    assert ok.reply() == {"ok": True, "command": "start", "state": "takeoff", "prev": "idle"}
    feed(core, 1.0, 1.1)
    kinds = [a.kind for a in core.on_tick(1.1, telemetry(1.1)).actions]
    assert kinds[:2] == [ActionKind.ARM, ActionKind.TAKEOFF]
    assert core.flying
    feed(core, 1.1, 1.2)
    rec, out = core.shutdown(1.2)
    assert rec is not None and rec.command == "land" and rec.ok
    land = out.actions
    assert land[0].kind is ActionKind.LAND
    # the drone of this synthetic scene sits on the floor: down at once, motors off, disarmed
    assert [a.kind for a in land[1:]] in ([], [ActionKind.STOP_MOTORS, ActionKind.DISARM])
    assert core.pilot.state.value in ("landing", "idle")


def test_status_names_what_the_operator_needs():
    core = Core(Config())
    core.set_body_names({"flapper": 1, "hand": 2, "chest": 3})
    feed(core, 0.0, 0.5)
    core.on_tick(0.5, telemetry(0.5))
    st = core.status(0.5)
    assert st["state"] == "idle"
    assert st["distances"]["d_hand_m"] == pytest.approx(np.hypot(0.5, 0.2), abs=0.02)
    assert st["link"]["connected"] and st["link"]["healthy"]
    assert not core.status(5.0)["link"]["healthy"]  # telemetry 4.5 s old
    assert st["bodies"]["drone"]["id"] == 1 and st["bodies"]["drone"]["trusted"]
    assert st["bodies"]["chest"]["rate_hz"] > 50
    for key in ("gesture", "last_fault", "interventions", "planner", "counters"):
        assert key in st


def _records(core: Core, log: RecordWriter) -> None:
    for k in range(round(0.0 * 120), round(1.0 * 120)):
        log.write(core.on_frame(frame(k, k / 120)).records)
    log.write(core.on_tick(1.0, telemetry(1.0)).records)
    log.write([core.command("start", 1.0)])
    for k in range(120, 132):
        log.write(core.on_frame(frame(k, k / 120)).records)
    log.write(core.on_tick(1.1, telemetry(1.1)).records)
    log.write(core.setpoint(1.1).records)


def test_records_make_the_flight_log_channels(tmp_path):
    path = tmp_path / "f.mcap"
    rec = Recorder(path)
    core = Core(Config())
    core.set_body_names({"flapper": 1, "hand": 2, "chest": 3})
    _records(core, RecordWriter(rec))
    rec.close()
    log = load_log(path)
    assert len(log.channel("/mocap/bodies")) == 3 * 132
    assert len(log.channel("/scene")) == 132  # every frame of a 120 Hz stream (≥ 100 Hz)
    assert log.channel("/flight/state").strings("state") == ["takeoff"]
    assert log.has("/gesture") and log.has("/radio/telemetry") and log.has("/events")


def test_a_failing_recorder_never_stops_the_flight():
    class Full:
        def write(self, channel, t, msg):
            raise OSError("No space left on device")

    core = Core(Config())
    core.set_body_names({"flapper": 1, "hand": 2, "chest": 3})
    writer = RecordWriter(Full())
    _records(core, writer)
    assert writer.recorder is None  # dropped after the first failure, logged once
    assert core.pilot.state.value == "takeoff"
