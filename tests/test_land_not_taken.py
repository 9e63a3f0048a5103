"""A land that did not take, in lockstep: a streamed setpoint delivered after the LAND.

The reordering radio of the stress harness (real time, udp://) can hand the drone the
setpoint streamed just before the LAND after it; the simulated firmware, like commander.c,
lets it win and forgets the on-board land. Here the lockstep radio replays that setpoint
(real CRTP bytes) after the LAND's hand-over burst, and the daemon must see the drone not descend,
send the land again, and in the end fly the descent itself, slowly through the last 15 cm,
to the floor — never leave it to the firmware's watchdog to cut the motors in the air, and
never stop them above the floor.
"""

from __future__ import annotations

from importlib import resources

import pytest
import yaml

from falconryd.radio import crtp
from falconryd.sim.lockstep import Lockstep
from falconryd.sim.scenarios import build_scenario
from falconryd.station import Datagram, Lane

LAND_AT_S = 7.0


def scenario() -> dict:
    """Take off, hover, the operator's `land` at 7 s (the user keeps the arm bent)."""
    text = (resources.files("falconryd.sim") / "scenarios" / "stay-approach.yaml").read_text()
    raw = yaml.safe_load(text)
    raw.update(name="late-setpoint", duration_s=20.0, expect={})
    raw["operator"]["commands"] = [{"t": LAND_AT_S, "command": "land"}]
    raw["human"]["script"] = []
    return raw


class LateSetpoint:
    """The uplink fault: the last streamed setpoint delivered again after each of the first
    `times` LANDs (CRTP high-level LAND_2). One LAND is one hand-over burst (the protocol
    repeats it for `crtp.LAND_RESEND_S`, which itself undoes a setpoint late by less); the
    setpoint comes LATE_S after its burst began, once the burst is over."""

    LATE_S = crtp.LAND_RESEND_S + 0.1

    def __init__(self, times: int) -> None:
        self.times = times
        self.replayed: list[float] = []
        self._last: bytes | None = None

    def __call__(
        self, d: Datagram, deliveries: list[tuple[float, bytes]], now: float
    ) -> list[tuple[float, bytes]]:
        if d.lane is Lane.SETPOINT:
            self._last = d.data
            return deliveries
        port, _ch, payload = crtp.split(d.data)
        is_land = port == crtp.PORT_SETPOINT_HL and payload[:1] == bytes([crtp.HL_LAND_2])
        if not is_land or self._last is None or len(self.replayed) >= self.times:
            return deliveries
        if self.replayed and now - self.replayed[-1] < self.LATE_S:
            return deliveries  # a repeat of the same burst
        self.replayed.append(now)
        t = max((t for t, _ in deliveries), default=now)
        return [*deliveries, (t + self.LATE_S, self._last)]


def fly(times: int, seed: int = 3) -> tuple[Lockstep, LateSetpoint, list[float]]:
    ls = Lockstep(build_scenario(scenario(), "late-setpoint.yaml", seed), seed=seed)
    fault = LateSetpoint(times)
    ls.radio_fault = fault
    ls.begin()
    heights_locked: list[float] = []  # the drone's height whenever it was locked or cut
    f = ls.world.flapper
    while ls.step():
        if (f.locked or not f.motors_on) and ls.now > LAND_AT_S:
            heights_locked.append(f.pz)
    ls.finish()
    return ls, fault, heights_locked


def not_taken(ls: Lockstep) -> list[dict]:
    return [e for e in ls.events if e.get("intervention") == "land_not_taken"]


@pytest.mark.parametrize("seed", [3, 11])
def test_a_setpoint_after_the_land_gets_the_land_sent_again_and_the_drone_lands(seed):
    ls, fault, cut = fly(times=1, seed=seed)
    assert len(fault.replayed) == 1
    ev = not_taken(ls)
    assert len(ev) == 1 and "LAND sent again (1 of 2)" in ev[0]["reason"], ev
    assert ev[0]["t"] - LAND_AT_S < 1.6  # before the firmware's 2 s watchdog (at ≈ 2.03 s)
    f = ls.world.flapper
    assert not f.locked and cut and max(cut) < 0.03  # the motors stopped on the floor only
    assert ls.station.state.value == "idle"


def test_without_the_late_setpoint_the_drone_locks_in_the_air():
    """The fault is real: with the land watch's verdict never coming, the replayed setpoint
    wins and the firmware's watchdog cuts the motors a metre up (what the watch prevents)."""
    from falconryd.safety import land_watch

    orig = land_watch.LandWatch.check
    land_watch.LandWatch.check = lambda self, *a, **k: None  # type: ignore[method-assign]
    try:
        ls, _fault, cut = fly(times=1)
    finally:
        land_watch.LandWatch.check = orig  # type: ignore[method-assign]
    assert ls.world.flapper.locked and max(cut) > 0.5


def test_a_land_that_never_takes_is_a_fault_the_daemon_flies_the_descent_to_the_floor():
    ls, fault, cut = fly(times=10)
    assert len(fault.replayed) == 3  # the LAND and the two sent again
    ev = not_taken(ls)
    assert "the daemon streams the descent" in ev[2]["reason"]
    assert "reached the floor: motors stopped" in ev[-1]["reason"]
    f = ls.world.flapper
    # the slow streamed descent ends on the floor (bench/stress.py's CUT_DROP_M: 5 cm), not
    # with a cut 15 cm up (a 12 cm fall at 1.6 m/s before)
    assert not f.locked and cut and max(cut) < 0.04
    assert f.pz < 0.01
    st = ls.station.status(ls.now)
    assert ls.station.state.value == "halted" and st["last_fault"] == "land_not_taken"


@pytest.mark.parametrize("seed", [1, 7])
def test_mavlink_under_loss_the_land_is_taken_once_and_ends_on_the_floor(seed):
    """An operator's `land` at 11 s through 30 % loss + 40 ms (bench/stress.py's lockstep
    battery's link, from 9 s): the LAND reached PX4 up to a second late (behind its
    MPC_LAND_SPEED write, resent), was judged "not taken" from its send time and sent again,
    each restarting the simulated descent from rest (the drone bounced 0.1 m up); then the
    daemon flew the descent and cut the motors 0.13 m above the floor (seeds 1 and 7 on main;
    5 of seeds 0–7 judged not taken there). Now: one LAND, on board, to the floor."""
    import copy

    from falconryd.sim.scenarios import load_scenario

    raw = copy.deepcopy(load_scenario("palm-landing").raw)
    raw["name"] = "land-under-loss"
    raw["faults"] = [
        {"kind": "packet_loss", "link": "radio", "rate": 0.3, "t": 9.0, "duration_s": 10.0},
        {"kind": "link_latency", "link": "radio", "extra_s": 0.04, "t": 9.0, "duration_s": 10.0},
    ]
    raw.setdefault("operator", {}).setdefault("commands", []).append({"t": 11.0, "command": "land"})
    raw["expect"] = {}
    ls = Lockstep(build_scenario(raw, "tests/test_land_not_taken.py"), seed=seed, backend="mavlink")
    ls.begin()
    f = ls.world.flapper
    cuts: list[float] = []  # heights where the motors went off
    on = f.motors_on
    while ls.step():
        if on and not f.motors_on:
            cuts.append(f.pz)
        on = f.motors_on
    ls.finish()
    assert not_taken(ls) == []
    assert len([e for e in ls.events if e.get("action") == "land"]) == 1
    assert cuts and max(cuts) < 0.02, cuts  # on the floor (bench/stress.py's CUT_DROP_M: 5 cm)
    assert not f.locked and ls.station.state.value == "idle"


def radio_air(seed: int, backend: str = "crazyradio") -> Lockstep:
    """palm-landing with the stress case radio-air's link (bench/stress.py): 30 % loss, +100 ms
    and 0–60 ms jitter from 10 s (1 s into the approach) to the end."""
    import copy

    from falconryd.sim.scenarios import load_scenario

    raw = copy.deepcopy(load_scenario("palm-landing").raw)
    raw["name"] = "radio-air"
    raw["faults"] = [
        {"kind": "packet_loss", "link": "radio", "rate": 0.3, "t": 10.0},
        {"kind": "link_latency", "link": "radio", "extra_s": 0.1, "jitter_s": 0.06, "t": 10.0},
    ]
    raw["expect"] = {}
    return Lockstep(build_scenario(raw, "tests/test_land_not_taken.py"), seed=seed, backend=backend)


def test_a_land_handed_over_through_a_bad_link_is_taken_never_left_to_the_watchdog():
    """The link goes bad 1 s into the approach (30 % loss, +100 ms, 0–60 ms jitter: the stress
    case radio-air): the daemon lands in place (`link_slow`). The LAND's hand-over
    (notify-setpoint-stop, then the on-board land) was sent once: lost, it left the drone to
    its 2 s setpoint watchdog, which cut the motors 1.29 m up (seed 1, a 4.7 m/s fall). It
    goes again for 0.5 s now: the drone lands, the motors stop at the floor. (Still open: the
    on-board estimate runs ~0.2 m behind on poses that late, and the descent overshoots the
    floor: it bounces, and the motors stop 6 cm up.)"""
    ls = radio_air(seed=1)
    ls.begin()
    f = ls.world.flapper
    cut_at: list[float] = []  # the drone's height whenever its motors were off in flight
    while ls.step():
        if ls.now > 10.0 and not f.motors_on and not cut_at:
            cut_at.append(f.pz)
    ls.finish()
    assert any(e.get("intervention") == "link_slow" for e in ls.events)
    assert not f.locked
    assert cut_at and cut_at[0] < 0.1, cut_at  # at the floor (1.29 m up before)
    assert ls.station.state.value in ("idle", "halted")


def test_a_land_denied_by_a_drone_already_down_is_not_a_fault():
    """The same bad link on MAVLink (seed 1): the land watch's LAND, resent through the loss,
    reached PX4 after it had landed and disarmed itself; PX4 denies a land on the ground. That
    is on record (`vehicle_refused`), not a failed command: the flight ended down, `idle`."""
    ls = radio_air(seed=1, backend="mavlink")
    ls.run()
    denied = [e for e in ls.events if e.get("kind") == "vehicle_refused"
              and e.get("action") == "land" and e.get("result") == "MAV_RESULT_DENIED"]  # fmt: skip
    assert denied, "the case needs a LAND that reached a drone already down"
    assert not [e for e in ls.events if e.get("intervention") == "command_failed"]
    assert ls.station.state.value == "idle"
