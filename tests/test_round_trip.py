"""The link's round trip: the probes both protocols time, and what the daemon does with it.

A link that answers, but late, is one the drone flies badly on: its poses and setpoints
arrive that old (bench/stress.py, +100 ms one way: the take-off overshot the speed cap).
The probes are real packets — a CRTP echo on the link-control port, a MAVLink TIMESYNC —
answered by the simulated vehicles as the firmware and PX4 answer them.
"""

from __future__ import annotations

import math

import pytest

from falconryd.config import Config, replace
from falconryd.radio import crtp
from falconryd.radio.crtp import CrtpProtocol
from falconryd.radio.mavlink_protocol import MavlinkProtocol
from falconryd.radio.round_trip import WINDOW, RoundTrips
from falconryd.safety.monitor import Action, SafetyMonitor
from falconryd.setpoint import Telemetry
from falconryd.sim.crtp_vehicle import CrtpVehicle
from falconryd.sim.flapper import Flapper
from falconryd.sim.mavlink_vehicle import MavlinkVehicle


def test_the_window_needs_a_few_answers_tolerates_one_slow_one_and_forgets_old_ones() -> None:
    w = RoundTrips()
    for k in range(WINDOW // 2 - 1):
        w.add(0.005, k * 0.1)
    assert w.value(0.4) is None  # too few to judge
    w.add(0.005, 0.4)
    assert w.value(0.4) == pytest.approx(0.005)
    w.add(0.4, 0.5)  # one late answer in the window: noise
    for k in range(6, 10):
        w.add(0.005, k * 0.1)
    assert w.value(0.9) == pytest.approx(0.005)
    w.add(0.3, 1.0)  # a second one: the link is slow
    assert w.value(1.0) == pytest.approx(0.3)
    assert w.value(10.0) is None  # nothing recent
    for bad in (-0.1, math.nan, math.inf, 1e6):
        w.add(bad, 10.0)
    assert w.value(10.0) is None


def _through(proto: CrtpProtocol | MavlinkProtocol, vehicle: CrtpVehicle | MavlinkVehicle,
             one_way_s: float) -> None:  # fmt: skip
    """2 s of the protocol polled at 100 Hz, every datagram answered by the simulated
    vehicle and each way delivered `one_way_s` late."""
    due: list[tuple[float, bytes]] = []
    t = 0.0
    while t < 2.0:
        t = round(t + 0.01, 6)
        for d in proto.poll(t):
            for r in vehicle.receive(d, t + one_way_s):
                due.append((t + 2 * one_way_s, r))
        for when, r in [x for x in due if x[0] <= t]:
            proto.receive(r, when)
        due = [x for x in due if x[0] > t]


def _crtp_rtt(one_way_s: float) -> float | None:
    proto = CrtpProtocol(pose_rate_hz=100.0)
    _through(proto, CrtpVehicle(Flapper(seed=1)), one_way_s)
    assert proto.tel.counters["rtt_probes_sent"] >= 19  # 10 Hz
    return proto.tel.rtt_s


def test_crtp_times_its_echo_probe_through_the_vehicle() -> None:
    assert _crtp_rtt(0.002) == pytest.approx(0.004, abs=0.011)  # answered within a poll
    assert _crtp_rtt(0.1) == pytest.approx(0.2, abs=0.011)


def test_the_crtp_probe_has_the_shape_of_cflibs_ping_and_its_own_header() -> None:
    """cflib's latency handler unpacks every echo as '<Bd' and ignores a header not its own
    (0): ours must be exactly 9 bytes, or it would raise in cflib's thread."""
    import struct

    from cflib.crazyflie.link_statistics import PING_HEADER

    proto = CrtpProtocol(pose_rate_hz=100.0)
    echoes = [p for p in proto.poll(1.0) if crtp.split(p)[:2] == (crtp.PORT_LINKCTRL, 0)]
    assert len(echoes) == 1
    payload = crtp.split(echoes[0])[2]
    header, sent = struct.unpack("<Bd", payload)
    assert header != PING_HEADER and sent == 1.0
    proto.receive(crtp.packet(crtp.PORT_LINKCTRL, 0, struct.pack("<Bd", PING_HEADER, 0.5)), 1.0)
    assert proto.tel.counters["rx_bad"] == 0  # cflib's own ping answer: not ours, not bad


def test_mavlink_times_its_timesync_probe_through_the_vehicle() -> None:
    proto = MavlinkProtocol(unix_offset_s=1.7e9)
    _through(proto, MavlinkVehicle(Flapper(seed=1), unix_offset_s=1.7e9), 0.09)
    assert proto.tel.rtt_s == pytest.approx(0.18, abs=0.011)


def test_a_slow_link_is_a_fault_that_lands_in_place() -> None:
    from test_safety import nominal  # the monitor's own scene: everything in order

    cfg = Config()
    slow = Telemetry(connected=True, last_rx_s=10.0, rtt_s=cfg.radio.link_rtt_max_s + 0.05)
    a = SafetyMonitor(cfg).assess(nominal(), slow, 10.0)
    assert a.action is Action.LAND and [f.kind for f in a.faults] == ["link_slow"]
    lenient = SafetyMonitor(replace(cfg, **{"radio.link_rtt_max_s": 1.0}))
    assert lenient.assess(nominal(), slow, 10.0).action is Action.NONE


def _slow_radio(t0: float) -> object:
    import copy

    from falconryd.sim.scenarios import build_scenario, load_scenario

    raw = copy.deepcopy(load_scenario("palm-landing").raw)
    raw["name"] = "slow-radio"
    # +100 ms each way from t0: what bench/stress.py's `delay` case does in real time
    raw["faults"] = [
        {"kind": "link_latency", "link": "radio", "extra_s": 0.1, "t": t0, "duration_s": 60.0}
    ]
    raw["expect"] = {"no_violations": True, "no_lock": True, "stays_in_fence": True}
    return build_scenario(raw, "tests/test_round_trip.py")


@pytest.mark.parametrize("backend", ["crazyradio", "mavlink"])
def test_a_link_that_turns_slow_mid_approach_lands_the_drone_in_place(backend: str) -> None:
    from falconryd.sim.lockstep import Lockstep

    ls = Lockstep(_slow_radio(9.0), seed=2, backend=backend)  # type: ignore[arg-type]
    r = ls.run()
    slow = [e for e in ls.events if e.get("intervention") == "link_slow"]
    assert slow and 9.0 < slow[0]["t"] <= 10.0  # within a second of the link turning slow
    assert slow[0]["value"] == pytest.approx(0.2, abs=0.02)  # the round trip it measured
    states = [e["state"] for e in ls.events if e.get("kind") == "state"]
    assert "final" not in states[states.index("failsafe") :]  # no approach on a slow link
    assert r.passed, r.checks  # no violation, no lock, inside the fence
    # the land watch allows for the slow link: the on-board land is not judged "not taken"
    # (+100 ms each way, the LAND reached the drone ~0.3 s late: without the allowance the
    # MAVLink flight sent it 3 times and flew the descent itself, ending halted)
    assert not [e for e in ls.events if e.get("intervention") == "land_not_taken"]
    assert ls.station.state.value == "idle"
    f = ls.world.flapper
    assert not f.motors_on and f.pz < 0.02  # down, in place (the floor), motors off
