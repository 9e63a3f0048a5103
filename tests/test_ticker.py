"""The tick schedule: absolute deadlines, no drift, overruns counted, missed ticks skipped."""

from __future__ import annotations

import asyncio
import random
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from falconryd.ticker import Schedule, Ticker, TickerError


class FakeTime:
    """Simulated clock; sleeping advances it by the requested delay plus injected jitter."""

    def __init__(self, start: float = 1000.0, jitter_s: float = 0.0, seed: int = 0) -> None:
        self.t = start
        self.jitter_s = jitter_s
        self.rng = random.Random(seed)

    def clock(self) -> float:
        return self.t

    async def sleep(self, dt: float) -> None:
        self.t += max(0.0, dt) + self.rng.uniform(0.0, self.jitter_s)
        await asyncio.sleep(0)


def test_schedule_rejects_bad_period():
    with pytest.raises(TickerError, match="period"):
        Schedule(0.0, 0.0)
    with pytest.raises(TickerError, match="period"):
        Schedule(float("nan"), 0.0)


def test_schedule_not_due_before_deadline():
    s = Schedule(0.1, 5.0)
    assert s.due(4.999) is None
    tick = s.due(5.0)
    assert tick is not None and tick.index == 0 and tick.skipped == 0
    assert s.due(5.0999) is None
    assert s.due(5.1).index == 1


def test_schedule_skips_missed_ticks_instead_of_bunching():
    s = Schedule(0.1, 0.0)
    assert s.due(0.0).index == 0
    tick = s.due(0.35)  # deadlines 0.1, 0.2, 0.3 passed: fire 3, skip 1 and 2
    assert tick.index == 3 and tick.skipped == 2
    assert tick.scheduled_s == pytest.approx(0.3)
    assert s.overruns == 1 and s.skipped == 2
    assert s.due(0.36) is None  # no catch-up burst
    assert s.deadline() == pytest.approx(0.4)


@settings(max_examples=50, deadline=None)
@given(
    period=st.sampled_from([0.1, 0.01, 0.02, 1 / 3]),
    lateness=st.lists(st.floats(0.0, 0.9), min_size=200, max_size=300),
)
def test_schedule_never_drifts(period, lateness):
    """Whatever the wake-up lateness (< 1 period), tick k is scheduled at exactly t0 + k·period."""
    t0 = 12345.678
    s = Schedule(period, t0)
    for k, late in enumerate(lateness):
        tick = s.due(t0 + k * period + late * period)
        assert tick is not None and tick.index == k and tick.skipped == 0
        assert tick.scheduled_s == pytest.approx(t0 + k * period, abs=1e-9)
    assert s.overruns == 0


@pytest.mark.parametrize("hz", [10.0, 100.0])
async def test_ticker_200_ticks_no_drift_on_simulated_time(hz):
    ft = FakeTime(jitter_s=0.2 / hz, seed=int(hz))
    period = 1.0 / hz
    ticker = Ticker(period, clock=ft.clock, sleep=ft.sleep)
    ticks = []
    await ticker.run(ticks.append, t0=ft.t, count=250)
    assert len(ticks) == 250
    t0 = ticks[0].scheduled_s
    for k, tick in enumerate(ticks):
        assert tick.index == k
        assert tick.scheduled_s == pytest.approx(t0 + k * period, abs=1e-9)
        assert 0.0 <= tick.lateness_s <= 0.2 * period + 1e-9
    # the 250th tick is where 250 periods say it is: no accumulated drift
    assert ticks[-1].fired_s - t0 == pytest.approx(249 * period, abs=0.2 * period + 1e-9)
    assert ticker.schedule.overruns == 0


async def test_ticker_counts_overruns_of_slow_ticks():
    ft = FakeTime()
    period = 0.01
    seen = []

    def work(tick):
        seen.append(tick)
        if tick.index in (10, 50):
            ft.t += 3.5 * period  # this tick ran 3.5 periods long

    ticker = Ticker(period, clock=ft.clock, sleep=ft.sleep)
    await ticker.run(work, t0=ft.t, count=200)
    s = ticker.schedule
    assert s.overruns == 2
    # deadlines 11, 12, 13 passed while tick 10 ran: 13 fires (late), 11 and 12 are skipped
    assert s.skipped == 4
    indices = [t.index for t in seen]
    assert indices[11] == 13 and seen[11].skipped == 2
    assert len(set(indices)) == len(indices) and indices == sorted(indices)
    # after an overrun the ticks are back on the original grid
    assert seen[-1].scheduled_s == pytest.approx(seen[0].scheduled_s + indices[-1] * period)


async def test_ticker_awaits_coroutine_ticks_and_reports_health():
    ft = FakeTime()
    ticker = Ticker(0.1, clock=ft.clock, sleep=ft.sleep)
    assert not ticker.healthy(ft.t)
    calls = []

    async def work(tick):
        calls.append(tick.index)
        await asyncio.sleep(0)

    await ticker.run(work, t0=ft.t, count=5)
    assert calls == [0, 1, 2, 3, 4]
    assert ticker.healthy(ft.t)
    assert not ticker.healthy(ft.t + 10.0)  # no tick for 10 s: unhealthy


async def test_ticker_stuck_tick_is_unhealthy():
    ft = FakeTime()
    ticker = Ticker(0.1, clock=ft.clock, sleep=ft.sleep)
    release = asyncio.Event()

    async def work(tick):
        if tick.index == 3:
            await release.wait()

    task = asyncio.create_task(ticker.run(work, t0=ft.t))
    while ticker.busy_since_s is None or ticker.schedule.next_index < 4:
        await asyncio.sleep(0)
    assert ticker.healthy(ft.t)
    ft.t += 1.0  # the stuck tick has now been running 10 periods
    assert not ticker.healthy(ft.t)
    release.set()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


@pytest.mark.realtime
@pytest.mark.parametrize("hz", [10.0, 100.0])
async def test_ticker_real_time_generous_bounds(hz):
    """Real clock: 200 ticks, the last on the grid (no drift), lateness within generous bounds."""
    period = 1.0 / hz
    n = 200 if hz == 100.0 else 12  # 10 Hz: 1.2 s of real time (200 ticks: simulated above)
    ticker = Ticker(period, spin_s=0.002)
    ticks = []
    t0 = time.monotonic() + 0.01
    await ticker.run(ticks.append, t0=t0, count=n)
    assert all(t.scheduled_s == pytest.approx(t0 + t.index * period, abs=1e-9) for t in ticks)
    lateness = sorted(t.lateness_s for t in ticks)
    # Generous: a loaded machine delays wake-ups by tens of ms (the schedule is exact on the
    # fake clock above; real-time lateness figures: bench/tick.py)
    assert lateness[len(lateness) // 2] < 0.05
    assert ticks[-1].index >= n - 1
    assert time.monotonic() - t0 < (ticks[-1].index + 1) * period + 2.0


@pytest.mark.parametrize(("stream_hz", "rate_hz"), [(120.0, 100.0), (120.0, 50.0), (120.0, 30.0)])
def test_decimator_holds_the_rate_and_never_bursts(stream_hz: float, rate_hz: float) -> None:
    from falconryd.ticker import Decimator

    d = Decimator(rate_hz)
    times = [k / stream_hz for k in range(int(2 * stream_hz))]
    passed = [t for t in times if d.due(t)]
    assert abs(len(passed) - 2 * rate_hz) <= 1  # the rate holds although it does not divide
    assert min(np.diff(passed)) >= 0.5 / rate_hz - 1e-9  # never a burst
    assert d.passed == len(passed) and d.dropped == len(times) - len(passed)
    # A gap builds no credit: after 1 s of silence, the next two events are a period apart.
    assert d.due(10.0) and not d.due(10.0 + 0.4 / rate_hz)
