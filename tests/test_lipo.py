"""The battery: the simulated 2S LiPo, its voltage in both vehicles' telemetry, the
daemon's watch (filter, thresholds, hold) and what the monitor and pilot do with it."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from falconryd.config import Config, replace
from falconryd.radio.base import Telemetry
from falconryd.safety.battery import BatteryWatch
from falconryd.safety.monitor import Action, SafetyMonitor
from falconryd.sim.flapper import Flapper
from falconryd.sim.lipo import OCV_CURVE, Lipo, open_circuit_v

CFG = Config()


def test_open_circuit_curve_is_monotonic_and_spans_a_lipo() -> None:
    socs = np.linspace(0, 1, 101)
    v = [open_circuit_v(s) for s in socs]
    assert all(b >= a for a, b in itertools.pairwise(v))
    assert open_circuit_v(1.0) == 4.2 and open_circuit_v(0.0) == 3.0
    assert open_circuit_v(2.0) == 4.2 and open_circuit_v(-1.0) == 3.0  # clamped
    assert [open_circuit_v(s) for s, _ in OCV_CURVE] == [x for _, x in OCV_CURVE]


def test_a_hover_from_full_lasts_five_to_six_minutes() -> None:
    """Hover current rises as the voltage falls (PWM ∝ 1/V to hold the weight)."""
    b = Lipo()
    assert b.voltage(0.15) == pytest.approx(8.37, abs=0.02)  # resting, full
    t, dt, low, crit = 0.0, 0.1, None, None
    while t < 900 and crit is None:
        b.draw(b.flapping_current(7.9 / max(b.voltage(), 5.0)), dt)
        t += dt
        if low is None and b.voltage() < CFG.safety.battery_low_v:
            low = t
        if b.voltage() < CFG.safety.battery_critical_v:
            crit = t
    assert low is not None and crit is not None
    assert 5.0 * 60 <= low <= 6.0 * 60 and low < crit <= 6.0 * 60, (low / 60, crit / 60)


def test_flapper_voltage_sags_with_thrust_and_falls_with_charge() -> None:
    f = Flapper(seed=1)
    f.set_support(lambda x, y: 0.0)
    f.step_to(0.5)
    rest = f.battery_v
    assert rest == pytest.approx(8.37, abs=0.02) and not f.motors_on
    f.arm(True)
    f.hl_takeoff(1.0, 2.0)
    for k in range(1, 301):  # 6 s, the pose fed as mocap would
        f.step_to(0.5 + 0.02 * k)
        f.external_pose(f.position, f.quaternion)
    hover = f.battery_v
    assert f.motors_on and rest - 0.7 < hover < rest - 0.3  # the load's sag
    assert f.battery_v == pytest.approx(7.9, abs=0.1)  # the voltage hover PWM was recorded at
    soc = f.lipo.soc
    assert 1.0 - soc == pytest.approx(6.0 * 2.55 / 3.6 / 300, rel=0.25)  # ≈ 2.5 A for 6 s
    low = Flapper(seed=1, battery_charge=0.1)
    low.step_to(0.5)
    assert low.battery_v < rest - 1.0  # a flat pack reads lower at rest


def test_battery_watch_filters_holds_and_latches() -> None:
    w = BatteryWatch.from_config(CFG)
    assert (w.low_v, w.critical_v, w.hold_s) == (6.4, 6.0, 5.0)  # the Flapper platform's
    assert w.update(None, 0.0) == "ok" and w.filtered_v is None
    t = 0.0
    for _ in range(20):  # 2 s at 7.5 V
        t += 0.1
        w.update(7.5, t)
    assert w.filtered_v == pytest.approx(7.5)
    w.update(5.0, t + 0.1)  # one sagging reading does not count
    assert w.level == "ok" and w.filtered_v > 6.4
    t += 0.1
    below = None
    while t < 30 and w.level == "ok":
        t += 0.1
        w.update(6.3, t)
        if below is None and w.filtered_v < 6.4:
            below = t
    assert w.level == "low" and t - below == pytest.approx(5.0, abs=0.11)
    for _ in range(50):  # a resting pack recovers: the level stays
        t += 0.1
        w.update(7.0, t)
    assert w.level == "low"
    for _ in range(30):
        t += 0.1
        w.update(5.8, t)
    assert w.level == "critical"
    assert w.update(float("nan"), t + 0.1) == "critical"  # garbage is ignored


def test_monitor_ranks_the_battery_faults_and_logs_them() -> None:
    from test_safety import link, nominal

    mon = SafetyMonitor(CFG)
    s = nominal()
    tel = link()
    for k in range(80):  # 8 s at 6.2 V: low after the filter's fall and the 5 s hold
        now = 10.0 + 0.1 * k
        tel = Telemetry(connected=True, last_rx_s=now, battery_v=6.2)
        a = mon.assess(s, tel, now)
    assert a.action is Action.LAND and a.worst.kind == "battery_low"
    ev = [e for e in mon.drain_events() if e.intervention.startswith("battery")]
    # crossing below low is logged at once (no new approach from then), low after the hold
    assert [e.intervention for e in ev] == ["battery_below_low", "battery_low"]
    assert ev[1].t - ev[0].t == pytest.approx(5.0, abs=0.11)
    for _ in range(30):
        now += 0.1
        a = mon.assess(s, Telemetry(connected=True, last_rx_s=now, battery_v=5.5), now)
    assert a.worst.kind == "battery_critical" and a.action is Action.LAND
    # a 1S drone (a Crazyflie) needs its own thresholds: they are configuration
    cf = replace(CFG, **{"safety.battery_low_v": 3.3, "safety.battery_critical_v": 3.1})
    mon = SafetyMonitor(cf)
    for k in range(80):
        now = 10.0 + 0.1 * k
        a = mon.assess(s, Telemetry(connected=True, last_rx_s=now, battery_v=3.9), now)
    assert a.action is Action.NONE and mon.battery.status()["level"] == "ok"


def test_battery_watch_takes_one_reading_per_instant_and_says_how_long_below_low() -> None:
    """The Pilot feeds the watch every tick and the monitor reads it again in the same tick:
    a second reading at the same `now` is no second sample of the filter."""
    w = BatteryWatch.from_config(CFG)
    w.update(7.5, 0.0)
    assert w.update(5.0, 0.0) == "ok" and w.filtered_v == 7.5  # same instant: ignored
    assert not w.below_low and w.below_low_s(0.0) is None
    assert w.status() == {"filtered_v": 7.5, "level": "ok", "below_low_s": None}
    t = 0.0
    while not w.below_low:
        t = round(t + 0.1, 6)
        w.update(6.2, t)
    since = t
    for _ in range(20):
        t = round(t + 0.1, 6)
        w.update(6.2, t)
    assert w.level == "ok" and w.below_low_s(t) == pytest.approx(t - since)
    assert w.status()["below_low_s"] == pytest.approx(2.0)


def _pilot_in_stay():
    from test_pilot import BENT, Run

    r = Run()
    r.airborne(palm=BENT)
    return r


def _tick(r, volts: float, palm):
    from test_pilot import AIR, scene

    r.t = round(r.t + 0.1, 6)
    telemetry = Telemetry(connected=True, last_rx_s=r.t, state="flying", battery_v=volts)
    return r.p.tick(scene(r.t, drone=AIR, palm=palm), telemetry, r.t)


def test_no_new_approach_while_the_battery_is_below_low_then_it_lands() -> None:
    """Below low the drone does not set off for the hand, even while the 5 s hold still
    runs; once held, it lands where it is (issue 10 §8)."""
    from test_pilot import STRETCHED

    from falconryd.fsm.flight import FlightState as S
    from falconryd.setpoint import ActionKind

    r = _pilot_in_stay()
    actions = []
    for _ in range(45):  # 4.5 s stretched at 6.3 V (filtered below low from the first reading)
        actions += _tick(r, 6.3, STRETCHED)
        assert r.p.state is S.STAY, r.t
    assert r.p.status()["battery"]["level"] == "ok" and r.p.safety.battery.below_low
    for _ in range(10):
        actions += _tick(r, 6.3, STRETCHED)
    assert r.p.state is S.FAILSAFE and r.p.status()["last_fault"] == "battery_low"
    assert ActionKind.LAND in [a.kind for a in actions]
    # the same arm, a healthy pack: it approaches
    r = _pilot_in_stay()
    for _ in range(20):
        _tick(r, 7.6, STRETCHED)
    assert r.p.state is S.APPROACH


def test_a_sag_that_recovers_only_delays_the_approach() -> None:
    from test_pilot import STRETCHED

    from falconryd.fsm.flight import FlightState as S

    r = _pilot_in_stay()
    for _ in range(20):  # 2 s of sag: below low, held < 5 s
        _tick(r, 6.2, STRETCHED)
        assert r.p.state is S.STAY
    for _ in range(40):  # the pack recovers: the filter rises back above low
        _tick(r, 7.6, STRETCHED)
        if r.p.state is S.APPROACH:
            break
    assert r.p.state is S.APPROACH and r.p.status()["battery"]["level"] == "ok"


def test_a_low_battery_lets_the_descent_onto_the_palm_finish() -> None:
    """In FINAL a low battery neither lands in place nor sends the drone back to STAY (which
    would climb off the palm only to land): the descent goes on to the touchdown."""
    import numpy as np
    from test_pilot import STRETCHED, Run, scene

    from falconryd.fsm.flight import FlightState as S

    r = Run()
    r.airborne()
    r.until(S.APPROACH, palm=STRETCHED)
    hover = STRETCHED + np.array([0.02, 0.0, 0.25])
    r.until(S.FINAL, drone=hover)
    for k in range(70):  # 7 s at 6.3 V over the palm: low after the hold
        r.t = round(r.t + 0.1, 6)
        tel = Telemetry(connected=True, last_rx_s=r.t, state="flying", battery_v=6.3)
        r.p.tick(scene(r.t, drone=hover), tel, r.t)
        assert r.p.state is S.FINAL, (k, r.p.state)
    assert r.p.status()["battery"]["level"] == "low"
    down = STRETCHED + np.array([0.01, 0.0, 0.01])
    for _ in range(20):
        r.t = round(r.t + 0.1, 6)
        tel = Telemetry(connected=True, last_rx_s=r.t, state="flying", battery_v=6.3)
        r.p.tick(scene(r.t, drone=down), tel, r.t)
    assert r.p.state is S.LANDED_ON_PALM


# --- a battery swap clears the latch (on the ground only) ----------------------------------


def _watch_tick(mon: SafetyMonitor, t: float, volts: float, connected: bool = True,
                landed: bool = True) -> str:  # fmt: skip
    tel = Telemetry(connected=connected, last_rx_s=t, battery_v=volts)
    return mon.watch_battery(tel, t, landed=landed)


def _latched_low(mon: SafetyMonitor) -> float:
    t = 0.0
    while mon.battery.level == "ok":
        t = round(t + 0.1, 6)
        _watch_tick(mon, t, 6.2)
        assert t < 20
    return t


def test_a_battery_swap_on_the_ground_clears_the_latched_level() -> None:
    mon = SafetyMonitor(CFG)
    t = _latched_low(mon)
    assert mon.battery.swap_v == CFG.preflight.min_battery_v  # 7.4 V: what a take-off needs
    for _ in range(5):  # unplugged: the link drops, the old reading is stale
        t = round(t + 0.1, 6)
        _watch_tick(mon, t, 6.2, connected=False)
    swapped = None
    for _ in range(80):  # a fresh pack, 8.2 V at rest
        t = round(t + 0.1, 6)
        if _watch_tick(mon, t, 8.2) == "ok" and swapped is None:
            swapped = t
    assert swapped is not None and mon.battery.filtered_v == pytest.approx(8.2)
    ev = [e for e in mon.drain_events() if e.intervention == "battery_swapped"]
    assert len(ev) == 1 and "the low level is cleared" in ev[0].reason
    assert ev[0].t == swapped and swapped - t + 8.0 >= CFG.safety.battery_hold_s


@pytest.mark.parametrize(
    "why", ["no link drop", "the old pack, recovered", "a drop in the air", "took off", "too short"]
)
def test_nothing_but_a_swap_held_on_the_ground_clears_it(why: str) -> None:
    mon = SafetyMonitor(CFG)
    t = _latched_low(mon)
    volts, drop, landed_at_drop, steps, air_after = 8.2, True, True, 80, None
    if why == "no link drop":
        drop = False
    elif why == "the old pack, recovered":
        volts = 7.0  # a flat pack at rest recovers a few tenths: not charge
    elif why == "a drop in the air":
        landed_at_drop = False
    elif why == "took off":
        air_after = 20  # 2 s after the reconnect the drone is in the air again
    elif why == "too short":
        steps = 45  # under the 5 s hold
    for _ in range(5):
        t = round(t + 0.1, 6)
        _watch_tick(mon, t, 6.2, connected=not drop, landed=landed_at_drop)
    for k in range(steps):
        t = round(t + 0.1, 6)
        level = _watch_tick(mon, t, volts, landed=air_after is None or k < air_after)
        assert level == "low", (why, k)
    assert not [e for e in mon.drain_events() if e.intervention == "battery_swapped"]


def test_after_a_swap_the_next_flight_approaches() -> None:
    """The Pilot end to end: a flight landed on a low battery; on the ground the pack is
    swapped (the link drops and comes back); the next flight approaches the palm."""
    from test_pilot import AIR, GROUND, STRETCHED, scene

    from falconryd.fsm.flight import FlightState as S

    r = _pilot_in_stay()
    while r.p.state is not S.FAILSAFE:
        _tick(r, 6.2, STRETCHED)
    assert r.p.status()["battery"]["level"] == "low"
    while r.p.state is not S.IDLE:
        r.t = round(r.t + 0.1, 6)
        tel = Telemetry(connected=True, last_rx_s=r.t, state="armed", battery_v=6.9)
        r.p.tick(scene(r.t, drone=GROUND, palm=STRETCHED), tel, r.t)
        assert r.t < 100
    for k in range(70):  # 0.5 s unplugged, then the new pack for 6.5 s
        r.t = round(r.t + 0.1, 6)
        tel = Telemetry(connected=k >= 5, last_rx_s=r.t, state="disarmed", battery_v=8.2)
        r.p.tick(scene(r.t, drone=GROUND, palm=STRETCHED), tel, r.t)
    assert r.p.status()["battery"]["level"] == "ok"
    r.p.command("start", r.t)
    for _ in range(80):
        r.t = round(r.t + 0.1, 6)
        tel = Telemetry(connected=True, last_rx_s=r.t, state="flying", battery_v=8.0)
        r.p.tick(scene(r.t, drone=AIR, palm=STRETCHED), tel, r.t)
    assert r.p.state is S.APPROACH


def _rest_volts(charge: float) -> float:
    f = Flapper(seed=1, battery_charge=charge)
    f.step_to(0.5)
    return f.battery_v


def test_the_low_battery_approach_pack_passes_the_preflight_gate_and_low_battery_does_not():
    """`low-battery-approach` is the real-time-flyable one: its pack reads at least
    `preflight.min_battery_v` at rest. `low-battery` (10–11.5 %) is refused `start` by the
    gate in real time; lockstep has no gate (the daemon's, not the Station's) and flies it
    as the test of a pack that runs low right after the take-off."""
    from falconryd.sim.scenarios import load_scenario

    gate = CFG.preflight.min_battery_v
    for seed in range(50):
        c = load_scenario("low-battery-approach").resolve(seed).drone.battery_charge
        assert _rest_volts(c) >= gate + 0.01, seed
        c = load_scenario("low-battery").resolve(seed).drone.battery_charge
        assert _rest_volts(c) < gate - 0.2, seed
    assert _rest_volts(0.27) < gate <= _rest_volts(0.28)  # the gate's 7.4 V is ≈ 27.5 %
