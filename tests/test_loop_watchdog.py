"""The daemon's own timing, pure parts on injected clocks: stalls, late ticks, thin streams,
and the frames a stall leaves queued in the socket buffer."""

from __future__ import annotations

import logging
import threading
import time

import pytest

from falconryd import loop_watchdog
from falconryd.loop_watchdog import (
    LONG_STALL_S,
    LoopWatchdog,
    StallMonitor,
    StreamMonitor,
    classify_stall,
    classify_tick,
)
from falconryd.mocap.staleness import LateFilter
from falconryd.safety.monitor import Action


def test_a_gap_between_beats_over_150_ms_is_a_stall() -> None:
    m = StallMonitor()
    assert m.beat(0.0) is None
    for k in range(1, 50):
        assert m.beat(k * 0.02) is None  # on time
    assert m.stalled_for(0.98 + 0.1) == pytest.approx(0.1)
    gap = m.beat(0.98 + 0.4)
    assert gap == pytest.approx(0.4) and m.stalls == 1 and m.max_stall_s == pytest.approx(0.4)
    assert m.beat(1.40) is None


def test_short_stalls_brake_long_ones_land() -> None:
    assert classify_stall(0.2).action is Action.BRAKE
    assert classify_stall(LONG_STALL_S).action is Action.LAND
    assert classify_stall(1.0).kind == "loop_stall_long" and "1.00 s" in classify_stall(1.0).reason
    assert classify_tick(0.08, 0.1) is None  # jitter of a busy host
    late = classify_tick(0.12, 0.1)
    assert late is not None and late.action is Action.BRAKE and late.kind == "tick_late"


def test_stream_gaps() -> None:
    s = StreamMonitor(0.02)
    assert s.sent(0.0) is None
    for k in range(1, 10):
        assert s.sent(k * 0.02) is None
    assert s.sent(0.18 + 0.1) is None  # 100 ms: thin, not yet a fault
    assert s.sent(0.28 + 0.2) is not None and s.gaps == 1
    s.reset()  # paused on purpose (the on-board commander flies): no gap
    assert s.sent(5.0) is None and s.gaps == 1


def test_the_watchdog_thread_notices_a_blocked_loop_while_it_lasts() -> None:
    m = StallMonitor()
    seen: list[float] = []
    got = threading.Event()

    def on_stall(s: float) -> None:
        seen.append(s)
        got.set()

    wd = LoopWatchdog(m, on_stall=on_stall)
    m.beat(time.monotonic())
    wd.start()
    try:
        # nobody beats: the "loop" is blocked; generous bound, a busy host may be slow
        assert got.wait(5.0)
        assert seen[0] > 0.15 and wd.seen == 1
    finally:
        wd.stop()
        wd.join(2.0)


def test_a_long_stall_logs_where_the_loop_thread_is_stuck(caplog, monkeypatch) -> None:
    monkeypatch.setattr(loop_watchdog, "STACK_AFTER_S", 0.3)
    m = StallMonitor()
    wd = LoopWatchdog(m)  # built on this thread: the "loop" thread

    def a_blocking_call_in_the_loop() -> None:
        end = time.monotonic() + 5.0
        while time.monotonic() < end and "stuck for" not in caplog.text:
            time.sleep(0.01)  # nobody beats

    m.beat(time.monotonic())
    with caplog.at_level(logging.WARNING, logger="falconryd"):
        wd.start()
        try:
            a_blocking_call_in_the_loop()
        finally:
            wd.stop()
            wd.join(2.0)
    stuck = [r.getMessage() for r in caplog.records if "stuck for" in r.getMessage()]
    assert len(stuck) == 1 and "a_blocking_call_in_the_loop" in stuck[0], caplog.text
    # the first warning, as the stall begins, already names where in one line
    first = [r.getMessage() for r in caplog.records if "not running for" in r.getMessage()]
    assert len(first) == 1 and "a_blocking_call_in_the_loop" in first[0], caplog.text
    assert "\n" not in first[0]


def test_frames_queued_during_a_stall_are_dropped_fresh_ones_pass() -> None:
    f = LateFilter()
    latency = 0.004
    for k in range(120):  # 1 s of 120 Hz frames, read as they arrive
        t = k / 120
        assert not f.late(t, 1000.0 + t + latency)
    # the daemon stops for 0.5 s; then reads the 60 queued frames within a few ms
    resume = 1000.0 + 1.5
    burst = [120 + k for k in range(60)]
    dropped = [f.late(n / 120, resume + 0.0001 * i) for i, n in enumerate(burst)]
    assert sum(dropped) >= 40  # all but the last 0.15 s worth
    assert not dropped[-1]  # the newest is fresh enough
    assert not f.late(180 / 120, 1000.0 + 180 / 120 + latency)  # and the stream goes on


def test_a_restarted_sender_clock_is_followed_not_dropped_forever() -> None:
    f = LateFilter()
    for k in range(240):
        assert not f.late(k / 120, 10.0 + k / 120)
    # the sender restarts its clock at 0 while ours runs on: everything looks 2 s "late" (a
    # jump over RESYNC_JUMP_S; less is a stream late as a whole, test_stale_poses)
    results = [f.late(k / 120, 12.0 + k / 120) for k in range(120)]
    assert results[0] and not any(results[80:])  # dropped for ≤ resync_s, then followed
