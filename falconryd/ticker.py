"""Fixed-rate ticks on absolute deadlines, sans-IO core plus an asyncio driver.

`Schedule` is pure: deadline k is `t0 + k·period`, never "last wake-up +
period", so ticks do not drift however late any single wake-up is. When a
wake-up comes after one or more later deadlines have already passed (the
loop was stalled or a tick ran long), that is one *overrun*: the missed
deadlines are counted and skipped, and the next tick is the next deadline
still in the future — never a burst of catch-up ticks (python-can's
broadcastmanager keeps due times the same way).

`Ticker` drives a Schedule with an injected clock and sleep (asyncio.sleep
by default), so tests can run it on simulated time.
"""

from __future__ import annotations

import asyncio
import inspect
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from falconryd.errors import FalconrydError


class TickerError(FalconrydError):
    """A tick schedule was set up with impossible values."""


@dataclass(frozen=True, slots=True)
class Tick:
    """One tick: its index k, the deadline it was scheduled for, and when it actually fired."""

    index: int
    scheduled_s: float
    fired_s: float
    skipped: int  # deadlines missed just before this tick (0 when on time)

    @property
    def lateness_s(self) -> float:
        return self.fired_s - self.scheduled_s


class Schedule:
    """Absolute-deadline schedule: which tick is due at `now`, with overruns counted."""

    def __init__(self, period_s: float, t0: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise TickerError(f"tick period: expected a positive number of seconds, got {period_s}")
        self.period_s = float(period_s)
        self.t0 = float(t0)
        self.next_index = 0
        self.ticks = 0
        self.overruns = 0  # wake-ups that found at least one later deadline already passed
        self.skipped = 0  # total deadlines skipped by those overruns
        self.max_lateness_s = 0.0

    def deadline(self, index: int | None = None) -> float:
        """The absolute time of tick `index` (default: the next one)."""
        k = self.next_index if index is None else index
        return self.t0 + k * self.period_s

    def due(self, now: float) -> Tick | None:
        """The tick to run at `now`, or None if the next deadline is still ahead.

        If deadlines after the next one have also passed, the newest passed
        deadline is the one that fires and the earlier ones are skipped.
        """
        if now < self.deadline():
            return None
        # The newest deadline not after now; max() guards float rounding at exact deadlines.
        k = max(self.next_index, math.floor((now - self.t0) / self.period_s))
        if self.deadline(k) > now:  # rounding put us one past
            k -= 1
        k = max(k, self.next_index)
        skipped = k - self.next_index
        if skipped:
            self.overruns += 1
            self.skipped += skipped
        tick = Tick(index=k, scheduled_s=self.deadline(k), fired_s=now, skipped=skipped)
        self.next_index = k + 1
        self.ticks += 1
        self.max_lateness_s = max(self.max_lateness_s, tick.lateness_s)
        return tick

    def stats(self) -> dict[str, Any]:
        return {
            "period_s": self.period_s,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "max_lateness_s": self.max_lateness_s,
        }


class Decimator:
    """At most one event per period on average, newest wins, nothing queued: the one limiter.

    Due times are k·period apart; an event up to `early_fraction` of a period
    before its due time counts (a stream whose rate does not divide the limit
    jitters around the due times), but two events are never closer than that
    fraction of a period, and after a gap the due times restart at the next
    event (no credit, no burst).
    """

    def __init__(self, rate_hz: float, early_fraction: float = 0.5) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise TickerError(f"decimator rate: expected a positive rate in Hz, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self._slack_s = early_fraction * self.period_s
        self.next_s = -math.inf
        self.last_s = -math.inf
        self.passed = 0
        self.dropped = 0

    def due(self, t: float) -> bool:
        """True (and the due time moves on) when an event at `t` may pass."""
        if t < self.next_s - self._slack_s or t - self.last_s < self._slack_s:
            self.dropped += 1
            return False
        self.last_s = t
        self.next_s += self.period_s
        if self.next_s <= t:  # fell behind (or the first event): restart the due times here
            self.next_s = t + self.period_s
        self.passed += 1
        return True


TickFn = Callable[[Tick], Awaitable[None] | None]


class Ticker:
    """Run `fn(tick)` on a Schedule, awaiting it if it is a coroutine function.

    `spin_s`: the last stretch before a deadline is waited with a blocking
    high-resolution `time.sleep` instead of the event loop, whose timers
    have only millisecond resolution (epoll); 0 disables it. The blocking
    part is bounded by `spin_s` per tick. Only used with the real clock.
    """

    def __init__(
        self,
        period_s: float,
        *,
        name: str = "tick",
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], Awaitable[Any]] = asyncio.sleep,
        spin_s: float = 0.0,
    ) -> None:
        self.period_s = period_s
        self.name = name
        self.clock = clock
        self.sleep = sleep
        self.spin_s = max(0.0, spin_s)
        self.schedule: Schedule | None = None
        self.last_tick_s: float | None = None  # clock time the last tick finished
        self.busy_since_s: float | None = None  # clock time the running tick started

    def healthy(self, now: float, tolerance_periods: float = 3.0) -> bool:
        """True when the loop ticked recently and no tick is stuck (for the watchdog)."""
        if self.last_tick_s is None:
            return False
        limit = tolerance_periods * self.period_s
        if self.busy_since_s is not None and now - self.busy_since_s > limit:
            return False
        return now - self.last_tick_s <= limit + self.period_s

    async def _wait_until(self, deadline: float) -> float:
        now = self.clock()
        while now < deadline:
            remaining = deadline - now
            if self.spin_s > 0 and remaining <= self.spin_s:
                time.sleep(remaining)  # sub-ms precision; blocks the loop for ≤ spin_s
            else:
                await self.sleep(remaining - self.spin_s)
            now = self.clock()
        return now

    async def run(self, fn: TickFn, *, t0: float | None = None, count: int | None = None) -> None:
        """Tick until cancelled (or `count` ticks); the first deadline is `t0` (default: now)."""
        start = self.clock() if t0 is None else t0
        self.schedule = sched = Schedule(self.period_s, start)
        done = 0
        while count is None or done < count:
            now = await self._wait_until(sched.deadline())
            tick = sched.due(now)
            if tick is None:  # clock went backwards? wait again
                continue
            self.busy_since_s = now
            try:
                result = fn(tick)  # a coroutine function's call is awaitable: awaited here
                if inspect.isawaitable(result):
                    await result
            finally:
                self.busy_since_s = None
                self.last_tick_s = self.clock()
            done += 1

    def stats(self) -> dict[str, Any]:
        return {"name": self.name, **(self.schedule.stats() if self.schedule else {})}
