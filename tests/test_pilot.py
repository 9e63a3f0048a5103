"""The Pilot: commands, the flight from takeoff to the palm and back, faults, status and events."""

from __future__ import annotations

import json

import numpy as np
import pytest

from falconryd.config import Config, replace
from falconryd.fsm.flight import FlightError, FlightState
from falconryd.pilot import (
    DESCENT_FLOOR_TIMEOUT_S,
    DESCENT_SLOW_MPS,
    HOVER_SETTLE_S,
    MAX_LAND_TRIES,
    TAKEOFF_SETTLE_S,
    Pilot,
)
from falconryd.planner.domains import Mode
from falconryd.safety.land_watch import smooth_fraction
from falconryd.scene import BodyState, Scene
from falconryd.setpoint import ActionKind, SetpointKind, Telemetry

S = FlightState
CFG = Config()
CHEST = np.array([0.0, 0.0, 1.3])
STRETCHED = np.array([0.6, 0.0, 1.05])
BENT = np.array([0.15, 0.0, 1.2])
GROUND = np.array([2.0, 0.2, 0.0])
AIR = np.array([2.0, 0.2, 1.0])


def body(p, v=(0.0, 0.0, 0.0), age=0.01, trusted=True) -> BodyState:
    return BodyState(
        np.asarray(p, float), np.asarray(v, float), np.array([0, 0, 0, 1.0]), age, trusted
    )


def scene(t, drone=AIR, palm=STRETCHED, drone_age=0.01, palm_ok=True, drone_v=(0, 0, 0)):
    d = None if drone is None else body(drone, drone_v, drone_age)
    return Scene(t, body(CHEST), body(palm, trusted=palm_ok), d)


def tel(t, drone=AIR, state: str | None = None) -> Telemetry:
    """The vehicle's own word, as a healthy link reports it: flying when up in the air."""
    if state is None:
        state = "flying" if drone is not None and drone[2] > 0.05 else "disarmed"
    return Telemetry(connected=True, last_rx_s=t, state=state)


def kinds(actions) -> list[ActionKind]:
    return [a.kind for a in actions]


class Run:
    """A Pilot ticked on a 10 Hz clock, with scenes supplied by the test."""

    def __init__(self, cfg: Config = CFG) -> None:
        self.p = Pilot(cfg)
        self.t = 0.0

    def tick(self, vehicle: str | None = None, **kw):
        self.t = round(self.t + 0.1, 6)
        return self.p.tick(scene(self.t, **kw), tel(self.t, kw.get("drone", AIR), vehicle), self.t)

    def until(self, state: FlightState, limit: float = 20.0, **kw) -> list:
        acts = []
        end = self.t + limit
        while self.p.state is not state:
            assert self.t < end, f"stuck in {self.p.state.value}"
            acts += self.tick(**kw)
        return acts

    def airborne(self, palm=BENT):
        self.tick(drone=GROUND, palm=palm)
        self.p.command("start", self.t)
        acts = self.tick(drone=GROUND, palm=palm)
        assert kinds(acts) == [ActionKind.ARM, ActionKind.TAKEOFF]
        self.until(S.STAY, drone=AIR, palm=palm)


def test_start_arms_and_takes_off_then_stays():
    r = Run()
    r.tick(drone=GROUND)
    r.p.command("start", r.t)
    acts = r.tick(drone=GROUND)
    assert kinds(acts) == [ActionKind.ARM, ActionKind.TAKEOFF]
    assert acts[1].height_m == CFG.flight.takeoff_height_m
    assert acts[1].duration_s == CFG.flight.takeoff_duration_s
    assert r.p.state is S.TAKEOFF and r.p.setpoint(scene(r.t), r.t) is None
    r.until(S.STAY, drone=AIR, palm=BENT)
    assert r.t >= CFG.flight.takeoff_duration_s + TAKEOFF_SETTLE_S
    sp = r.p.setpoint(scene(r.t, palm=BENT), r.t)
    assert sp is not None and sp.kind is SetpointKind.VELOCITY


@pytest.mark.parametrize(
    ("state", "name"),
    [(S.IDLE, "stop"), (S.IDLE, "land"), (S.IDLE, "reset"), (S.STAY, "start"), (S.STAY, "reset")],
)
def test_illegal_command_names_event_and_state_and_changes_nothing(state, name):
    r = Run()
    if state is S.STAY:
        r.airborne()
    with pytest.raises(FlightError, match=f"'{name}' is not allowed in state '{state.value}'"):
        r.p.command(name, r.t)
    assert r.p.state is state


def test_unknown_command_is_refused():
    with pytest.raises(FlightError, match="'jump'"):
        Pilot(CFG).command("jump", 0.0)


def test_gesture_drives_stay_and_approach_after_the_hover_settles():
    r = Run()
    r.airborne()
    t_stay = r.t
    r.until(S.APPROACH, palm=STRETCHED)
    assert r.t >= t_stay + HOVER_SETTLE_S - 0.1
    r.until(S.STAY, palm=BENT)
    r.until(S.APPROACH, palm=STRETCHED)
    # an unseen palm means STAY at once
    r.tick(palm=STRETCHED, palm_ok=False)
    assert r.p.state is S.STAY


def test_approach_final_touchdown_then_relaunch_from_the_palm():
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    hover = STRETCHED + np.array([0.0, 0.0, 0.25])
    r.until(S.FINAL, drone=hover + np.array([0.02, 0.0, 0.0]))
    sp = r.p.setpoint(scene(r.t, drone=hover), r.t)
    assert sp.kind is SetpointKind.VELOCITY
    acts = r.until(S.LANDED_ON_PALM, drone=STRETCHED + np.array([0.01, 0.0, 0.01]))
    assert ActionKind.STOP_MOTORS in kinds(acts)
    assert r.p.setpoint(scene(r.t, drone=STRETCHED), r.t) is None
    r.tick(drone=STRETCHED, palm=BENT)  # gestures don't relaunch
    assert r.p.state is S.LANDED_ON_PALM
    r.p.command("start", r.t)
    acts = r.tick(drone=STRETCHED)
    assert kinds(acts) == [ActionKind.ARM, ActionKind.TAKEOFF]
    assert acts[1].height_m >= STRETCHED[2] + 0.3


def test_final_aborts_on_a_bend_or_when_the_palm_moves_away():
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    hover = STRETCHED + np.array([0.0, 0.0, 0.25])
    r.until(S.FINAL, drone=hover)
    r.tick(drone=hover, palm=STRETCHED + np.array([0.0, 0.3, 0.0]))
    assert r.p.state is S.APPROACH
    r.until(S.FINAL, drone=hover)
    r.until(S.STAY, drone=hover, palm=BENT)


def test_palm_landing_then_stop_disarms():
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    r.until(S.FINAL, drone=STRETCHED + np.array([0.0, 0.0, 0.25]))
    r.until(S.LANDED_ON_PALM, drone=STRETCHED)
    r.p.command("stop", r.t)
    acts = r.tick(drone=STRETCHED)
    assert r.p.state is S.IDLE and ActionKind.DISARM in kinds(acts)


def test_land_hands_over_to_the_onboard_commander_in_place():
    r = Run()
    r.airborne()
    r.p.command("land", r.t)
    acts = r.tick(palm=BENT)
    assert kinds(acts) == [ActionKind.LAND] and acts[0].height_m == 0.0
    assert r.p.setpoint(scene(r.t), r.t) is None  # the high-level commander flies
    acts = r.until(S.IDLE, drone=GROUND, palm=BENT)
    assert kinds(acts) == [ActionKind.STOP_MOTORS, ActionKind.DISARM]


def test_stop_flies_back_to_the_takeoff_point_then_lands():
    r = Run()
    r.airborne()
    away = AIR + np.array([-1.0, 0.5, 0.0])
    r.tick(drone=away, palm=BENT)
    r.p.command("stop", r.t)
    acts = r.tick(drone=away, palm=BENT)
    assert r.p.state is S.LANDING and acts == []
    sp = r.p.setpoint(scene(r.t, drone=away, palm=BENT), r.t + 0.5)
    r.p.tick(scene(r.t + 0.5, drone=away, palm=BENT), tel(r.t + 0.5), r.t + 0.5)
    sp = r.p.setpoint(scene(r.t + 1.0, drone=away, palm=BENT), r.t + 1.0)
    # heading back toward the takeoff point (GROUND's x/y), at the same altitude
    home = GROUND[:2] - away[:2]
    assert float(np.dot(sp.velocity[:2], home)) > 0
    r.t += 1.0
    acts = r.until(S.LANDING, drone=AIR, palm=BENT)  # already landing: a no-op wait
    acts = r.tick(drone=AIR, palm=BENT)
    assert ActionKind.LAND in kinds(acts)


def test_estop_latches_until_reset():
    r = Run()
    r.airborne()
    r.p.command("estop", r.t)
    assert kinds(r.tick(palm=BENT)) == [ActionKind.EMERGENCY_STOP]
    assert r.p.setpoint(scene(r.t), r.t) is None
    with pytest.raises(FlightError):
        r.p.command("start", r.t)
    r.p.command("reset", r.t)
    assert r.p.state is S.IDLE


def test_stale_drone_pose_brakes_and_hovers_then_recovers():
    r = Run()
    r.airborne()
    r.tick(palm=BENT, drone_age=0.2)
    assert r.p.state is S.FAILSAFE and r.p.status()["failsafe"] == "brake"
    assert r.p.setpoint(scene(r.t, drone_age=0.2), r.t).kind is SetpointKind.HOVER
    r.until(S.STAY, palm=BENT)
    assert r.p.status()["last_fault"] == "drone_stale"


def test_lost_drone_pose_lands_in_place_slowly_and_escalation_wins():
    r = Run()
    r.airborne()
    r.tick(palm=BENT, drone_age=0.2)
    acts = r.tick(palm=BENT, drone_age=0.8)
    assert r.p.state is S.FAILSAFE and kinds(acts) == [ActionKind.LAND]
    assert acts[0].duration_s >= AIR[2] / CFG.flight.landing_speed_mps - 1e-9
    # a landing in place does not resume when the pose comes back
    for _ in range(10):
        r.tick(palm=BENT)
    assert r.p.state in (S.FAILSAFE, S.IDLE)
    r.until(S.IDLE, drone=GROUND, palm=BENT)


def test_between_ticks_a_stale_pose_hovers_at_once():
    r = Run()
    r.airborne()
    sp = r.p.setpoint(scene(r.t, drone_age=0.15, palm=BENT), r.t + 0.02)
    assert sp.kind is SetpointKind.HOVER


def test_setpoints_go_through_the_gate():
    from falconryd.safety.gate import Gate

    cfg = replace(CFG, **{"safety.v_max_mps": 0.5, "planner.v_max_mps": 0.5})
    r = Run(cfg)
    gate = Gate(cfg, r.p.safety)
    r.airborne()
    # the drone is far from its reference: the trim alone would ask for > v_max
    sc = scene(r.t, drone=AIR + np.array([3.0, 0.0, 0.0]), palm=BENT)
    sp = gate.setpoint(r.p.setpoint(sc, r.t), sc, r.t)
    assert np.linalg.norm(sp.velocity) <= 0.5 + 1e-9
    assert r.p.status()["interventions"] >= 1


def test_status_and_events_are_json():
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    st = r.p.status()
    json.dumps(st)
    assert st["state"] == "approach" and st["planner"] == "smooth" and st["gesture"] == "approach"
    assert st["d"] == pytest.approx(np.linalg.norm(STRETCHED - CHEST))
    ev = [e.as_dict() for e in r.p.drain_events()]
    json.dumps(ev)
    states = [(e["prev"], e["state"], e["event"]) for e in ev if e["kind"] == "state"]
    assert states == [
        ("idle", "takeoff", "start"),
        ("takeoff", "stay", "airborne"),
        ("stay", "approach", "stretch"),
    ]
    assert any(e["kind"] == "gesture" for e in ev)
    assert r.p.drain_events() == []
    assert r.p.reference() is not None


def test_paper_planner_is_selectable():
    r = Run(replace(CFG, **{"planner.kind": "paper"}))
    r.airborne()
    sp = r.p.setpoint(scene(r.t, palm=BENT), r.t)
    assert sp.kind is SetpointKind.POSITION and r.p.status()["planner"] == "paper"


def test_an_anticipated_bend_brakes_before_the_state_changes():
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    # the reference gets going toward the palm
    for _ in range(15):
        r.tick(drone=r.p.planner.p.copy(), palm=STRETCHED)
    speed0 = np.linalg.norm(r.p.planner.v)
    assert speed0 > 0.2
    # the arm starts bending fast: d (0.65 m) still well above d_th, falling at 1.4 m/s
    palm = STRETCHED.copy()
    bending = Scene(
        r.t + 0.1,
        body(CHEST),
        BodyState(palm, np.array([-1.5, 0.0, 0.0]), np.array([0, 0, 0, 1.0]), 0.01, True),
        body(r.p.planner.p.copy()),
    )
    r.t = round(r.t + 0.1, 6)
    r.p.tick(bending, tel(r.t), r.t)
    assert r.p.state is S.APPROACH and r.p.status()["bend_anticipated"]
    assert r.p.planner.mode is Mode.BRAKE
    r.p.setpoint(bending, r.t + 0.3)
    assert np.linalg.norm(r.p.planner.v) < speed0  # slowing while still in APPROACH


# --- believing the vehicle -----------------------------------------------------------------


def silent(t: float, last_rx: float) -> Telemetry:
    """The link as a dead vehicle leaves it: nothing heard since `last_rx`."""
    return Telemetry(connected=False, last_rx_s=last_rx, state="link lost")


def test_takeoff_the_vehicle_does_not_confirm_is_a_fault_not_airborne():
    r = Run()
    r.tick(drone=GROUND)
    r.p.command("start", r.t)
    r.tick(drone=GROUND)
    # the drone never leaves the floor and says it is disarmed (arming refused)
    acts = r.until(S.FAILSAFE, drone=GROUND, vehicle="disarmed")
    assert r.p.state is S.FAILSAFE and ActionKind.LAND in kinds(acts)
    assert r.p.status()["last_fault"] == "takeoff_failed"
    assert not any(getattr(e, "state", None) == "stay" for e in r.p.drain_events())
    # once the vehicle confirms it is down: halted (a fault ended it), never idle by itself
    r.until(S.HALTED, drone=GROUND)
    with pytest.raises(FlightError):
        r.p.command("start", r.t)
    r.p.command("reset", r.t)
    assert r.p.state is S.IDLE


def test_a_dead_link_never_ends_landed_or_idle():
    """The world killed mid-approach: LAND cannot be confirmed, so the daemon never says
    `landed` (the issue's case ended `landed → idle` after 3.9 s)."""
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    t_dead = r.t
    acts = []
    for _ in range(100):  # 10 s with nothing from the vehicle, mocap still seeing it fall
        r.t = round(r.t + 0.1, 6)
        acts += r.p.tick(scene(r.t, drone=GROUND), silent(r.t, t_dead), r.t)
    assert r.p.state is S.FAILSAFE, r.p.state
    assert r.p.status()["last_fault"] == "link_lost" and r.p.status()["needs_reset"]
    assert ActionKind.LAND not in kinds(acts)  # hold: nothing would reach the drone anyway
    r.p.command("land", r.t)  # the operator asks for a landing: it cannot be sent
    (land,) = r.p.tick(scene(r.t, drone=GROUND), silent(r.t, t_dead), r.t)
    assert land.kind is ActionKind.LAND and r.p.state is S.LANDING
    r.p.action_failed(land, "the link is down", r.t)
    for _ in range(15):
        r.t = round(r.t + 0.1, 6)
        acts = r.p.tick(scene(r.t, drone=GROUND), silent(r.t, t_dead), r.t)
        if ActionKind.LAND in kinds(acts):
            break
    else:
        raise AssertionError("the failed LAND was not sent again")
    for _ in range(50):
        r.t = round(r.t + 0.1, 6)
        r.p.tick(scene(r.t, drone=GROUND), silent(r.t, t_dead), r.t)
    assert r.p.state is S.LANDING  # not confirmed: never landed
    ev = r.p.drain_events()
    assert any(getattr(e, "intervention", None) == "command_failed" for e in ev)
    assert not any(getattr(e, "state", None) in ("idle", "halted") for e in ev)


def test_a_flight_that_lost_its_link_lands_when_it_is_back_and_waits_for_reset():
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    t_lost = r.t
    for _ in range(8):  # 0.8 s of silence: hold
        r.t = round(r.t + 0.1, 6)
        r.p.tick(scene(r.t), silent(r.t, t_lost), r.t)
    assert r.p.state is S.FAILSAFE and r.p.status()["failsafe"] == "hold"
    # the link is back: no resuming the flight; land in place
    acts = r.tick(palm=STRETCHED)
    assert ActionKind.LAND in kinds(acts) and r.p.state is S.FAILSAFE
    for _ in range(30):
        r.tick(palm=STRETCHED)
        assert r.p.state is S.FAILSAFE  # never back to stay / approach
    r.until(S.HALTED, drone=GROUND, palm=STRETCHED)
    assert r.p.status()["needs_reset"] == "the radio link was lost"
    with pytest.raises(FlightError):
        r.p.command("start", r.t)
    r.p.command("reset", r.t)
    assert r.p.state is S.IDLE and r.p.status()["needs_reset"] is None


def test_a_lock_the_vehicle_reports_in_flight_is_an_event_and_latches():
    r = Run()
    r.airborne()
    r.tick(palm=BENT, vehicle="locked")  # its emergency-stop watchdog cut the motors
    assert r.p.state is S.ESTOP and r.p.status()["last_fault"] == "vehicle_locked"
    ev = r.p.drain_events()
    locked = [e for e in ev if getattr(e, "intervention", None) == "vehicle_locked"]
    assert locked and "locked" in locked[0].reason


def test_landing_is_confirmed_by_the_vehicle_not_by_the_clock():
    r = Run()
    r.airborne()
    r.p.command("land", r.t)
    # mocap sees the drone down, the vehicle says it flies: no "landed" whatever the time
    for _ in range(80):
        r.tick(vehicle="flying", drone=GROUND, palm=BENT)
    assert r.p.state is S.LANDING
    acts = r.until(S.IDLE, drone=GROUND, palm=BENT)
    assert kinds(acts) == [ActionKind.STOP_MOTORS, ActionKind.DISARM]


ON_PALM = STRETCHED + np.array([0.01, 0.0, 0.01])


def landed_on_the_palm() -> tuple[Run, np.ndarray]:
    """A Pilot that flew the approach and touched down on the stretched palm."""
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    hover = STRETCHED + np.array([0.0, 0.0, 0.25])
    r.until(S.FINAL, drone=hover + np.array([0.02, 0.0, 0.0]))
    r.until(S.LANDED_ON_PALM, drone=ON_PALM)
    return r, ON_PALM


def test_motors_that_start_again_after_the_touchdown_are_stopped_again_then_estopped():
    # A setpoint that overtook the stop on the link restarts the motors on the palm: the
    # vehicle's own word (still flying) brings the stop again, then an emergency stop.
    r, on_palm = landed_on_the_palm()
    landed_at = r.t
    stops: list[tuple[float, ActionKind]] = []
    for _ in range(40):  # 4 s of "flying" on the palm
        stops += [(r.t, k) for k in kinds(r.tick(vehicle="flying", drone=on_palm))]
    first = stops[0][0] - landed_at
    assert 0.3 <= first <= 0.5, stops  # not before the vehicle could have answered the stop
    sent = [k for _, k in stops]
    assert sent == [ActionKind.STOP_MOTORS] * 5 + [ActionKind.EMERGENCY_STOP] * (len(sent) - 5)
    assert len(sent) > 5
    ev = [e for e in r.p.drain_events() if getattr(e, "intervention", None) == "motors_still_on"]
    assert ev and "still flies" in ev[0].reason and ev[-1].reason.endswith("emergency stop")
    assert r.p.status()["last_fault"] == "motors_still_on"


def test_a_vehicle_that_rests_after_the_touchdown_gets_no_second_stop():
    r, on_palm = landed_on_the_palm()
    acts = [a for _ in range(30) for a in r.tick(vehicle="armed", drone=on_palm)]
    assert acts == []


# --- a land that did not take (safety.land_watch) ------------------------------------------


def landing(r: Run) -> tuple[float, float]:
    """`land` in STAY at AIR: the LAND's time and duration."""
    r.airborne()
    r.p.command("land", r.t)
    acts = r.tick(palm=BENT)
    assert kinds(acts) == [ActionKind.LAND]
    return r.t, acts[0].duration_s


def following(z0: float, t0: float, dur: float, t: float) -> np.ndarray:
    """Where a drone that takes the land is at t: the on-board 7th-order descent."""
    return np.array([AIR[0], AIR[1], z0 * (1.0 - smooth_fraction((t - t0) / dur))])


def land_events(r: Run) -> list:
    return [e for e in r.p.drain_events() if getattr(e, "intervention", "") == "land_not_taken"]


def test_a_land_the_drone_follows_is_left_alone():
    r = Run()
    t0, dur = landing(r)
    acts = []
    while r.t < t0 + dur + 0.3:
        acts += r.tick(drone=following(float(AIR[2]), t0, dur, r.t + 0.1), palm=BENT)
    assert land_events(r) == [] and ActionKind.LAND not in kinds(acts)
    assert r.p.state is S.IDLE and kinds(acts) == [ActionKind.STOP_MOTORS, ActionKind.DISARM]


def test_a_land_the_drone_does_not_follow_is_sent_again_then_the_daemon_flies_the_descent():
    # A streamed setpoint that reached the drone after the LAND won on board: the drone holds.
    r = Run()
    t0, _ = landing(r)
    sent: list[tuple[float, ActionKind]] = []
    while r.t < t0 + 6.0:
        sent += [(r.t - t0, k) for k in kinds(r.tick(palm=BENT))]
    lands = [t for t, k in sent if k is ActionKind.LAND]
    assert len(lands) == MAX_LAND_TRIES
    assert lands[0] < 1.6  # well before the firmware's 2 s streamed-setpoint watchdog
    ev = land_events(r)
    assert [e.reason.endswith(f"LAND sent again ({i} of {MAX_LAND_TRIES})")
            for i, e in enumerate(ev[:-1], 1)] == [True] * MAX_LAND_TRIES  # fmt: skip
    assert "the daemon streams the descent" in ev[-1].reason
    assert r.p.status()["last_fault"] == "land_not_taken"
    sp = r.p.setpoint(scene(r.t, palm=BENT), r.t)
    assert sp is not None and sp.kind is SetpointKind.VELOCITY
    assert sp.velocity[2] == -CFG.flight.landing_speed_mps and sp.velocity[:2].tolist() == [0, 0]
    # Through the last 15 cm slowly, the motors still on: no cut in the air.
    down = np.array([0.0, 0.0, -DESCENT_SLOW_MPS])
    for z in (0.14, 0.1, 0.06, 0.04):
        low = np.array([AIR[0], AIR[1], z])
        assert kinds(r.tick(drone=low, palm=BENT, drone_v=down)) == []
        sp = r.p.setpoint(scene(r.t, drone=low, palm=BENT, drone_v=down), r.t)
        assert sp is not None and sp.velocity[2] == -DESCENT_SLOW_MPS
    # On the floor and still: the motors stop, the stream ends; the flight ends HALTED.
    floor = np.array([AIR[0], AIR[1], 0.005])
    assert kinds(r.tick(drone=floor, palm=BENT, vehicle="flying")) == [ActionKind.STOP_MOTORS]
    assert "reached the floor: motors stopped 0.01 m above the floor" in land_events(r)[-1].reason
    assert r.p.setpoint(scene(r.t, drone=floor, palm=BENT), r.t) is None
    r.until(S.HALTED, drone=GROUND, palm=BENT)
    assert r.p.status()["needs_reset"] == "a land did not take"


def test_the_streamed_descent_stops_short_of_a_higher_floor_after_a_while():
    # Resting on something above the ground it expected (a mat, a box): still, 8 cm up.
    r = Run()
    t0, _ = landing(r)
    while r.p.setpoint(scene(r.t, palm=BENT), r.t) is None:  # until it streams the descent
        assert r.t < t0 + 6.0
        r.tick(palm=BENT)
    mat = np.array([AIR[0], AIR[1], 0.08])
    acts = []
    t_low = r.t + 0.1
    while r.t < t_low + DESCENT_FLOOR_TIMEOUT_S + 0.5:
        acts += [(r.t - t_low, k) for k in kinds(r.tick(drone=mat, palm=BENT))]
    assert [k for _, k in acts] == [ActionKind.STOP_MOTORS]
    assert acts[0][0] == pytest.approx(DESCENT_FLOOR_TIMEOUT_S, abs=0.11)
    assert "stopped short of the floor" in land_events(r)[-1].reason


def test_a_drone_that_climbs_during_the_land_gets_it_again_at_once():
    r = Run()
    t0, _ = landing(r)
    acts = r.tick(drone=AIR + np.array([0.0, 0.0, 0.1]), palm=BENT)
    acts += r.tick(drone=AIR + np.array([0.0, 0.0, 0.12]), palm=BENT)
    assert kinds(acts) == [ActionKind.LAND] and r.t - t0 <= 0.25
    assert "climbs" in land_events(r)[0].reason


def test_near_the_floor_a_land_that_does_not_take_is_streamed_down_slowly_not_cut():
    r = Run()
    r.airborne()
    low = np.array([AIR[0], AIR[1], 0.14])
    r.tick(drone=low, palm=BENT)
    r.p.command("land", r.t)
    acts = []
    for _ in range(20):
        acts += r.tick(drone=low, palm=BENT)
    assert kinds(acts) == [ActionKind.LAND]  # no cut 14 cm up, and no LAND again
    ev = land_events(r)
    assert len(ev) == 1 and "near the floor" in ev[0].reason
    assert ev[0].reason.endswith("the daemon streams the descent")
    sp = r.p.setpoint(scene(r.t, drone=low, palm=BENT), r.t)
    assert sp is not None and sp.velocity[2] == -DESCENT_SLOW_MPS
    assert kinds(r.tick(drone=GROUND, palm=BENT, vehicle="flying")) == [ActionKind.STOP_MOTORS]
    r.until(S.HALTED, drone=GROUND, palm=BENT)


def test_a_land_the_vehicle_has_not_acknowledged_is_not_judged_yet():
    # MAVLink under loss: the LAND waits behind its speed parameter and is resent; the drone
    # holds until the vehicle has it. Its clock starts at the acknowledgement.
    r = Run()
    r.airborne()
    r.p.command("land", r.t)
    t0 = r.t
    pending = Telemetry(connected=True, last_rx_s=0.0, state="flying", land_unconfirmed=True)
    acts = []
    while r.t < t0 + 3.0:  # the hold would be judged "not descending" after ~1.1 s
        r.t = round(r.t + 0.1, 6)
        pending.last_rx_s = r.t
        acts += r.p.tick(scene(r.t, palm=BENT), pending, r.t)
    assert kinds(acts) == [ActionKind.LAND] and land_events(r) == []
    t1 = r.t  # acknowledged now: from here the drone must descend, or the LAND goes again
    acts = []
    while r.t < t1 + 2.0:
        acts += r.tick(palm=BENT)
    assert ActionKind.LAND in kinds(acts)
    assert "descended 0.00 m in 1." in land_events(r)[0].reason


def test_near_the_floor_a_drone_that_climbs_during_the_land_gets_it_again_not_a_cut():
    # A LAND sent 0.1 m up during the take-off's climb (the vehicle still flies its takeoff,
    # e.g. a retried command it accepted late): stopping the motors would drop it from higher.
    r = Run()
    r.airborne()
    z = 0.03
    r.tick(drone=np.array([AIR[0], AIR[1], z]), palm=BENT)
    r.p.command("land", r.t)
    acts = []
    for _ in range(5):
        z += 0.03  # climbing at 0.3 m/s: judged "climbs" at 0.15 m, within the cut height
        acts += r.tick(drone=np.array([AIR[0], AIR[1], z]), palm=BENT)
    assert ActionKind.STOP_MOTORS not in kinds(acts)
    assert kinds(acts) == [ActionKind.LAND, ActionKind.LAND]  # the land, then sent again
    assert "climbs" in land_events(r)[0].reason


def test_a_land_that_ends_on_the_palm_is_not_judged():
    # A failsafe land over the stretched palm stops on it: above the floor, on purpose.
    r = Run()
    r.airborne()
    r.p.command("land", r.t)
    assert kinds(r.tick(drone=ON_PALM, palm=STRETCHED)) == [ActionKind.LAND]
    for _ in range(60):
        assert ActionKind.LAND not in kinds(r.tick(drone=ON_PALM, palm=STRETCHED))
    assert land_events(r) == []


def test_the_streamed_descent_that_comes_down_on_the_palm_stops_there():
    # Straight down over a hand held out under it: no more pushing down onto the palm.
    r = Run()
    t0, _ = landing(r)
    while r.p.setpoint(scene(r.t, palm=BENT), r.t) is None:  # until it streams the descent
        assert r.t < t0 + 6.0
        r.tick(palm=BENT)
    acts = kinds(r.tick(drone=ON_PALM, palm=STRETCHED, vehicle="flying"))
    assert acts == [ActionKind.STOP_MOTORS]
    assert "came down on the palm" in land_events(r)[-1].reason


def test_touchdown_judges_the_speed_against_where_the_palm_goes_not_its_tremor():
    """Down on a palm that stays where it is but trembles (the tracker's velocity 0.3 m/s,
    changing sign), the drone still descending at 0.13 m/s: relative to the tracker's palm
    velocity that is over `touchdown_speed_mps`, relative to the palm's drift it is not."""
    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    hover = STRETCHED + np.array([0.0, 0.0, 0.25])
    r.until(S.FINAL, drone=hover)
    low = STRETCHED + np.array([0.01, 0.0, 0.02])
    for k in range(10):
        r.t = round(r.t + 0.1, 6)
        tremor = np.array([0.0, 0.3 * (-1) ** k, 0.0])
        s = Scene(r.t, body(CHEST), body(STRETCHED, tremor), body(low, (0.0, 0.0, -0.13)))
        acts = r.p.tick(s, tel(r.t, low), r.t)
        if r.p.state is S.LANDED_ON_PALM:
            break
    assert r.p.state is S.LANDED_ON_PALM
    assert ActionKind.STOP_MOTORS in kinds(acts)
    assert np.linalg.norm([0.0, 0.3, 0.13]) > CFG.planner.touchdown_speed_mps  # it would fail
