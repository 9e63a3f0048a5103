"""Lockstep: the real core against the simulated world on simulated time, bytes and all."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from falconryd.flightlog.reader import load_log
from falconryd.sim.lockstep import Lockstep, run_scenario


@pytest.mark.parametrize("backend", ["crazyradio", "mavlink"])
def test_palm_landing_on_each_backend(backend: str, tmp_path: Path) -> None:
    run = Lockstep("palm-landing", seed=3, backend=backend, log_path=tmp_path / "f.mcap")
    r = run.run()
    assert r.final_state == "landed_on_palm", r.events[-5:]
    assert r.passed, r.checks
    m = r.metrics
    assert m["landed"] and not m["violations"]
    assert m["landing_error_m"] < 0.05
    # Every datagram went through the codecs: the vehicle decoded real setpoints and poses.
    assert run.protocol.telemetry().counters["setpoints_sent"] > 100
    assert run.motive.counters["frames"] > 1000
    log = load_log(tmp_path / "f.mcap")
    for channel in ("/truth", "/scene", "/flight/state", "/setpoint", "/planner/reference"):
        assert len(log.channel(channel).t) > 0, channel


def test_same_seed_same_flight(tmp_path: Path) -> None:
    a = run_scenario("palm-landing", seed=11, log_path=tmp_path / "a.mcap")
    b = run_scenario("palm-landing", seed=11, log_path=tmp_path / "b.mcap")
    c = run_scenario("palm-landing", seed=12, log_path=tmp_path / "c.mcap")
    keys = ("rmse_m", "lag_s", "landing_error_m", "time_to_land_s", "min_chest_distance_m")
    assert [a.metrics[k] for k in keys] == [b.metrics[k] for k in keys]
    assert [a.metrics[k] for k in keys] != [c.metrics[k] for k in keys]


def test_lockstep_is_faster_than_real_time(tmp_path: Path) -> None:
    import time

    t0 = time.process_time()
    r = run_scenario("palm-landing", seed=1, log_path=tmp_path / "f.mcap")
    cpu = time.process_time() - t0
    # Faster than real time, in CPU time. About 13x with the log on an idle 2-core box, but a
    # loaded one inflates CPU time too (3.6x measured at load 11 beside two CPU burners: cache
    # and core sharing), so the test asks only what the name says; the speed figures and their
    # regressions are bench/lockstep_speed.py's.
    assert r.sim_time_s / cpu > 1.0, f"{r.sim_time_s / cpu:.1f}x real time"


def test_metrics_from_memory_equal_reading_the_log_back(tmp_path: Path) -> None:
    # The lockstep computes its metrics from the recorder's kept messages, not the file:
    # both must give the same flight log, message for message.
    import numpy as np

    from falconryd.flightlog.metrics import compute_metrics

    run = Lockstep("user-occluded", seed=1, log_path=tmp_path / "f.mcap")
    r = run.run()
    assert run.recorder is not None
    mem, disk = run.recorder.flight_log(), load_log(tmp_path / "f.mcap")
    assert mem.channels.keys() == disk.channels.keys()
    for name, ch in disk.channels.items():
        assert np.array_equal(mem.channel(name).t, ch.t), name
        assert mem.channel(name).messages == ch.messages, name
    assert compute_metrics(tmp_path / "f.mcap") == r.metrics


def test_the_planners_r_p_is_the_simulated_users_arm() -> None:
    """The config describes the person in the room: r_p follows each seed's arm (0.55–0.75 m)."""
    arms = set()
    for seed in (0, 1, 2):
        ls = Lockstep("palm-landing", seed=seed)
        assert ls.cfg.user.arm_length_m == ls.world.human.arm_length
        assert ls.core.pilot.geo.r_p == ls.world.human.arm_length
        arms.add(ls.cfg.user.arm_length_m)
    assert len(arms) == 3 and all(0.55 <= a <= 0.75 for a in arms)


def test_the_radio_link_delivers_in_order_the_mocap_link_may_not() -> None:
    """Jitter delays a radio datagram, never lets it overtake the one sent before it (the
    Crazyradio sends one acknowledged packet at a time): reordered, the setpoint streamed
    just before a LAND would arrive after it and the firmware would drop its land."""
    import random

    from falconryd.sim.lockstep import _Link
    from falconryd.sim.scenarios import load_scenario
    from falconryd.sim.world import World

    world = World(load_scenario("low-battery"), 0)
    radio = _Link(world, "radio", random.Random(1))
    mocap = _Link(world, "mocap", random.Random(1))
    sent = [0.001 * (k // 3) for k in range(300)]  # three datagrams per instant
    r = [t for now in sent for t, _ in radio.carry(b"x", now)]
    m = [t for now in sent for t, _ in mocap.carry(b"x", now)]
    assert r == sorted(r) and min(t - s for t, s in zip(r, sent, strict=True)) >= 0
    assert m != sorted(m)  # the same jitter on UDP reorders: the radio's order is the rule


def test_a_fault_is_named_in_the_log_with_its_state_change(caplog, tmp_path: Path) -> None:
    """`flight: approach → failsafe (fault)` alone does not say which fault it was."""
    with caplog.at_level(logging.INFO, logger="falconryd"):
        r = run_scenario("drone-mocap-dropout", seed=3, log_path=tmp_path / "f.mcap")
    assert r.passed, r.checks
    lines = [m.getMessage() for m in caplog.records if "(fault" in m.getMessage()]
    assert lines, caplog.text
    assert all(" — " in ln for ln in lines), lines
    assert any("drone_stale" in ln for ln in lines), lines
