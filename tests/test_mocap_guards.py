"""The pure mocap guards of issue 12: the pose gate, the stream guard, the airborne tracker,
and the monitor's fence fault — then the issue's pose attacks flown in lockstep."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from falconryd.config import Config
from falconryd.mocap.stream_guard import StreamGuard
from falconryd.mocap.tracker import Tracker
from falconryd.safety.monitor import Action, SafetyMonitor
from falconryd.safety.pose_gate import FAULT, GateLimits, PoseGate
from falconryd.scene import BodyState, MocapFrame, RigidBodySample, Scene

CFG = Config()
DT = 1 / 120


def gate() -> PoseGate:
    return PoseGate(GateLimits.from_config(CFG))


def fly(g: PoseGate, start, v, n: int, t0: float = 0.0):
    """n poses at 120 Hz moving at constant velocity v; the verdicts."""
    p0 = np.asarray(start, dtype=float)
    return [g.check(p0 + np.asarray(v) * k * DT, t=t0 + k * DT) for k in range(n)]


# ---------------------------------------------------------------------- pose gate


def test_gate_accepts_real_flight_up_to_a_flappers_speed_and_acceleration() -> None:
    g = gate()
    assert all(v.accepted for v in fly(g, (2.5, 0, 1), (-3.0, 0, 0), 120))  # 3 m/s, 1 s
    # accelerating at 8 m/s² from rest for 0.4 s, then braking
    g2, t, p, vel = gate(), 0.0, np.array([0.0, 0.0, 1.0]), np.zeros(3)
    for k in range(96):
        a = np.array([8.0 if k < 48 else -8.0, 0.0, 0.0])
        vel = vel + a * DT
        p = p + vel * DT
        t += DT
        assert g2.check(p, t=t).accepted, (k, g2.last_reason)
    assert g2.fault is None


@pytest.mark.parametrize(
    ("pose", "after_s", "reason"),
    [
        ((3.0e38, 0.0, 1.0), DT, "outside the fence"),
        ((1.0, -20.0, 1.0), DT, "outside the fence"),
        ((1.0, 0.0, 50.0), DT, "outside the fence"),
        ((1.0 + 1.5, 0.0, 1.0), DT, "jump of 1.5 m"),
        ((1.0, 0.3, 1.0), 0.1, "off its course"),  # reachable at 4 m/s, not from rest
        ((math.nan, 0.0, 1.0), DT, "not finite"),
        ((math.inf, 0.0, 1.0), DT, "not finite"),
    ],
)
def test_gate_rejects_the_issues_poses(pose, after_s, reason) -> None:
    g = gate()
    fly(g, (1.0, 0, 1), (0, 0, 0), 10)
    v = g.check(pose, t=9 * DT + after_s)
    assert not v.accepted and reason in (v.reason or ""), v


def test_gate_rejects_invalid_and_stale_then_names_the_fault_and_recovers() -> None:
    g = gate()
    fly(g, (2.0, 0, 1), (0, 0, 0), 10)
    assert g.check((2.0, 0, 1), t=0.1, tracking_valid=False).reason == "tracking not valid"
    assert "stale" in (g.check((2.0, 0, 1), t=0.11, latency_s=0.5).reason or "")
    for k in range(10):  # a run of +1.5 m poses: the fault after fault_after of them
        g.check((3.5, 0, 1), t=0.12 + k * DT)
    assert g.fault is not None and g.fault.startswith(FAULT) and "jump" in g.fault
    assert g.check((2.0, 0, 1), t=0.25).accepted  # the genuine pose again: fault clears
    assert g.fault is None and g.rejected == 12


def test_gate_never_drifts_onto_a_held_offset() -> None:
    """+1.5 m held for 0.5 s (the issue: the tracker adopted it after 42 ms): never accepted."""
    g = gate()
    fly(g, (2.0, 0, 1), (-0.5, 0, 0), 60)
    t0 = 60 * DT
    verdicts = [g.check((2.0 - 0.5 * (t0 + k * DT) + 1.5, 0, 1), t=t0 + k * DT) for k in range(60)]
    assert not any(v.accepted for v in verdicts)


# ---------------------------------------------------------------------- stream guard


def test_stream_guard_source_is_motives_learned_port_only() -> None:
    sg = StreamGuard()
    assert not sg.source_ok(("10.0.0.5", 1511))  # before the handshake: nothing
    sg.learn("10.0.0.5", 1511, 1510)
    assert sg.source_ok(("10.0.0.5", 1511))
    assert not sg.source_ok(("10.0.0.5", 40000))  # same address, another port
    assert not sg.source_ok(("10.0.0.9", 1511))
    assert sg.counters["foreign_port"] == 3


def test_stream_guard_port_of_a_server_that_streams_elsewhere_is_learned_once() -> None:
    sg = StreamGuard()
    sg.learn("10.0.0.5", 1511, 1510)
    assert sg.source_ok(("10.0.0.5", 50123))  # the first frame after SERVERINFO binds
    assert not sg.source_ok(("10.0.0.5", 50999))
    assert sg.source_ok(("10.0.0.5", 1511))  # the announced port still wins over a guess
    assert not sg.source_ok(("10.0.0.5", 50123))


def test_one_wild_frame_number_does_not_blank_the_stream() -> None:
    sg = StreamGuard()
    taken = [sg.frame_ok(n, n * DT) for n in range(1, 101)]
    assert all(taken)
    assert not sg.frame_ok(100 + 59, 100.2 * DT)  # the issue's last + 59
    genuine = [sg.frame_ok(n, n * DT) for n in range(101, 160)]
    assert all(genuine)  # the next 59 genuine frames all pass (they were "duplicates")
    assert sg.counters["wild"] == 1


def test_motive_restart_and_a_gap_are_followed() -> None:
    sg = StreamGuard()
    for n in range(5000, 5100):
        sg.frame_ok(n, n * DT)
    t = 5100 * DT
    assert not sg.frame_ok(1, t)  # restarted: held as a candidate ...
    assert sg.frame_ok(2, t + DT) and sg.frame_ok(3, t + 2 * DT)  # ... confirmed by the next
    assert sg.counters["renumbered"] == 1
    assert not sg.frame_ok(3, t + 3 * DT)  # a duplicate
    assert sg.frame_ok(3 + 240, t + 2.1)  # two seconds of silence, then on
    assert not sg.frame_ok(3 + 240 - 10, t + 2.11)  # late and reordered


def test_malformed_burst_is_the_named_fault_for_a_while() -> None:
    sg = StreamGuard()
    for k in range(19):
        sg.malformed(k * 0.01)
    assert sg.fault(0.2) is None
    sg.malformed(0.2)
    fault = sg.fault(0.21)
    assert fault is not None and fault.startswith("mocap stream corrupt")
    assert sg.fault(1.3) is None  # hold time over without more
    for k in range(30):  # sparse errors never raise it
        sg.malformed(2.0 + k * 0.2)
    assert sg.counters["corrupt_bursts"] == 1


# ---------------------------------------------------------------------- tracker, monitor


def _frame(n: int, drone) -> MocapFrame:
    t = n * DT
    q = (0.0, 0.0, 0.0, 1.0)
    return MocapFrame(n, t, t, (RigidBodySample(1, tuple(drone), q, 0.0005, True),))


@pytest.mark.parametrize("airborne", [True, False])
def test_tracker_never_adopts_a_jumped_drone_while_airborne(airborne: bool) -> None:
    tr = Tracker(CFG.mocap, CFG.tracker)
    tr.set_body_ids({"drone": 1})
    tr.airborne = airborne
    for n in range(1, 61):
        tr.ingest(_frame(n, (2.0, 0.0, 1.0)))
    for n in range(61, 61 + CFG.tracker.reset_after_rejects + 2):
        tr.ingest(_frame(n, (3.5, 0.0, 1.0)))  # +1.5 m held
    resets = tr.stats(100 * DT)["drone"]["resets"]
    if airborne:  # never re-initialised onto the jump (the pose gate keeps it from the filter)
        assert resets == 0
    else:  # on the ground: re-initialised at the new place after reset_after_rejects
        assert resets == 1
        d = tr.body("drone", 100 * DT)
        assert d is not None and d.position[0] == pytest.approx(3.5, abs=0.01)


def test_drone_outside_the_fence_is_a_fault_whatever_the_planner_says() -> None:
    mon = SafetyMonitor(CFG)

    def body(p) -> BodyState:
        return BodyState(np.array(p, float), np.zeros(3), np.array([0, 0, 0, 1.0]), 0.0, True)

    chest, palm = body((0, 0, 1.3)), body((0.5, 0, 1.1))
    inside = mon.assess(Scene(1.0, chest, palm, body((2.9, 0, 1))), None, 1.0)
    assert "outside_fence" not in {f.kind for f in inside.faults}
    out = mon.assess(Scene(1.0, chest, palm, body((3.3, 0, 1))), None, 1.0)
    assert out.action is Action.LAND and out.worst is not None
    assert out.worst.kind == "outside_fence" and out.worst.value == pytest.approx(0.3)


# ---------------------------------------------------------------------- lockstep attacks


def _attacked(offset, duration_s: float, log: Path):
    import yaml

    from falconryd.sim.lockstep import Lockstep
    from falconryd.sim.scenarios import build_scenario

    raw = yaml.safe_load(
        """
name: pose-attack
duration_s: 30
operator: {start_s: 2.0}
drone: {position: [2.5, 0.0, 0.0], yaw_deg: 180}
human: {height_m: 1.7, arm_length_m: 0.65, position: [0, 0], facing_deg: 0, gesture: bent,
        script: [{t: 8.0, action: stretch}]}
expect: {no_violations: true, stays_in_fence: true, min_chest_distance_m: 0.45}
"""
    )
    raw["faults"] = [
        {"kind": "mocap_offset", "body": "drone", "t": 10.5, "duration_s": duration_s,
         "offset": list(offset)}
    ]  # fmt: skip
    run = Lockstep(build_scenario(raw, "pose-attack", 0), seed=0, log_path=log)
    return run, run.run()


@pytest.mark.parametrize(
    ("offset", "duration_s"),
    [((1.5, 0.0, 0.0), 0.3),
     ((3.0e38, 0.0, 0.0), 0.5)],
)  # fmt: skip
def test_pose_attacks_end_safe_with_the_named_fault(offset, duration_s, tmp_path: Path) -> None:
    run, res = _attacked(offset, duration_s, tmp_path / "flight.mcap")
    assert res.passed, res.checks  # no violation, inside the fence, never near the chest
    assert res.final_state in {"landed_on_palm", "idle", "landed", "failsafe", "landing"}
    from falconryd.flightlog.reader import load_log

    log = load_log(tmp_path / "flight.mcap")
    reasons = [str(m.get("reason")) for m in log.channel("/safety/intervention").messages]
    assert any(FAULT in r for r in reasons), reasons[:10]
    assert "failsafe" in res.observed.states  # braked (then recovered or landed in place)
    assert run.core.counters["poses_refused"] >= 6
    m = res.metrics
    assert not m["violations"], m["violations"]
    # what the issue measured: the true speed stays a flight's, the drone never lurches in
    print(
        f"attack {offset} for {duration_s} s: final {res.final_state}, "
        f"min chest distance {m.get('min_chest_distance_m')}, peak speed {m.get('peak_speed_mps')}"
    )


# ---------------------------------------------------------------------- the receiver, real UDP


async def test_receiver_drops_frames_from_motives_address_but_another_port() -> None:
    """The issue: 2,000 of 2,000 frames from the server's IP, another source port, accepted."""
    import socket

    from test_receiver import running, settings, start_motive, until

    from falconryd.mocap.receiver import MocapReceiver

    motive, port = await start_motive(multicast=False)
    got: list[MocapFrame] = []
    rx = MocapReceiver(settings(port, silence_timeout_s=5.0), got.append)
    async with running(rx):
        await asyncio_wait(rx.ready.wait(), 3.0)
        motive.send_frame()  # genuine: binds Motive's port
        await until(lambda: len(got) == 1)
        rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rogue.bind(("127.0.0.1", 0))  # Motive's address, another port
        n = motive.frame_number
        for _ in range(200):
            rogue.sendto(motive.frame(y=9.0), motive.client)
        rogue.close()
        motive.frame_number = n  # the forgeries used numbers of their own
        await until(lambda: rx.counters["foreign_port"] >= 200)
        motive.send_frame()
        await until(lambda: len(got) >= 2)
        assert all(f.body(1).position[2] == pytest.approx(1.5) for f in got)  # never the 9.0
    motive.transport.close()


async def test_receiver_survives_a_wild_frame_number_and_names_a_malformed_burst() -> None:
    from test_receiver import running, settings, start_motive, until

    from falconryd.mocap.receiver import MocapReceiver

    motive, port = await start_motive(multicast=False)
    got: list[MocapFrame] = []
    rx = MocapReceiver(settings(port, silence_timeout_s=5.0), got.append)
    async with running(rx):
        await asyncio_wait(rx.ready.wait(), 3.0)
        for _ in range(5):
            motive.send_frame()
            await until(lambda: len(got) == motive.frame_number)
        n = motive.frame_number
        motive.frame_number = n + 58  # the next frame is last + 59
        motive.send_frame()
        motive.frame_number = n
        await until(lambda: rx.client.guard.counters["wild"] == 1)
        for k in range(1, 11):  # genuine frames go on: none is a "duplicate"
            motive.send_frame()
            await until(lambda k=k: len(got) == 5 + k)
        assert rx.fault(rx.clock()) is None
        for _ in range(30):  # a burst of malformed datagrams from Motive's own socket
            motive.transport.sendto(b"\x07\x00\x10\x00garbage-garbage!", motive.client)
        await until(lambda: rx.counters["malformed"] >= 30)
        fault = rx.fault(rx.clock())
        assert fault is not None and fault.startswith("mocap stream corrupt")
        assert rx.stats(rx.clock())["fault"] == fault
    motive.transport.close()


async def asyncio_wait(aw, timeout: float):
    import asyncio

    return await asyncio.wait_for(aw, timeout)
