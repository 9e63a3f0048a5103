"""The daemon watches its own timing: event-loop stalls, late ticks, a thin setpoint stream.

Pure parts (injected clocks, tested on simulated time):

* `StallMonitor` — the loop calls `beat(now)` every `BEAT_PERIOD_S`; a gap
  between beats over the threshold (150 ms) is a stall, returned when the
  loop runs again. `stalled_for(now)` is how long the loop has been silent.
* `StreamMonitor` — the setpoint stream's gaps: `sent(now)` returns the gap
  when one is over `gap_periods` periods.
* `classify_stall`, `classify_tick` — which failsafe a timing fault asks
  for: a short stall or a tick a period late brakes and hovers, a long stall
  lands in place.

The edge: `LoopWatchdog`, a thread that notices the loop not running while
it is stalled (a blocking call, a starved process) and says so in the log at
once — the loop itself can only tell afterwards. When the whole process is
stopped (SIGSTOP) the thread stops too; the loop's own beat then reports the
stall on SIGCONT. The daemon acts on the loop's report (it is the one that
can command the drone). A stall that lasts past `STACK_AFTER_S` also logs where
the loop thread is stuck (its Python stack), once per stall: the one clue a
hung process leaves for whoever reads the journal.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

from falconryd.safety.monitor import Action

log = logging.getLogger("falconryd.watchdog")

BEAT_PERIOD_S = 0.02
STALL_THRESHOLD_S = 0.15  # the loop not running longer than this is a stall
LONG_STALL_S = 0.5  # a stall this long lands in place (shorter: brake and hover)
# A tick a whole period late (its deadline missed: an overrun) is a fault (brake). Less is
# the ordinary jitter of a busy host: braking on it would stop every loaded flight.
TICK_LATE_FRACTION = 1.0
# No setpoint for this many periods (150 ms at 50 Hz, as long as a stall): too thin a stream.
SETPOINT_GAP_PERIODS = 7.5
FAULT_HOLD_S = 0.5  # a timing fault stays active this long after it was seen


@dataclass(frozen=True, slots=True)
class TimingFault:
    kind: str  # loop_stall | loop_stall_long | tick_late | setpoint_gap
    action: Action
    reason: str
    value: float


def classify_stall(gap_s: float) -> TimingFault:
    """A stall of `gap_s`: brake and hover when short, land in place when long."""
    if gap_s >= LONG_STALL_S:
        return TimingFault(
            "loop_stall_long", Action.LAND, f"the daemon stalled for {gap_s:.2f} s", gap_s
        )
    return TimingFault("loop_stall", Action.BRAKE, f"the daemon stalled for {gap_s:.2f} s", gap_s)


def classify_tick(lateness_s: float, period_s: float) -> TimingFault | None:
    """A tick later than `TICK_LATE_FRACTION` periods brakes; None when on time."""
    if lateness_s <= TICK_LATE_FRACTION * period_s:
        return None
    return TimingFault(
        "tick_late", Action.BRAKE, f"planner tick {lateness_s * 1000:.0f} ms late", lateness_s
    )


class StallMonitor:
    """Beats from the loop; a gap over `threshold_s` between two beats is a stall."""

    def __init__(self, threshold_s: float = STALL_THRESHOLD_S) -> None:
        self.threshold_s = threshold_s
        self.last_beat_s: float | None = None
        self.stalls = 0
        self.max_stall_s = 0.0
        self._lock = threading.Lock()  # beat() on the loop, stalled_for() on the thread

    def beat(self, now: float) -> float | None:
        """Called by the loop; the length of the stall that just ended, else None."""
        with self._lock:
            last, self.last_beat_s = self.last_beat_s, now
        if last is None:
            return None
        gap = now - last
        if gap <= self.threshold_s:
            return None
        self.stalls += 1
        self.max_stall_s = max(self.max_stall_s, gap)
        return gap

    def stalled_for(self, now: float) -> float:
        """How long the loop has not beaten (0 before the first beat)."""
        with self._lock:
            last = self.last_beat_s
        return 0.0 if last is None else max(0.0, now - last)


class StreamMonitor:
    """A stream that should run at `period_s`: gaps over `gap_periods` periods are counted."""

    def __init__(self, period_s: float, gap_periods: float = SETPOINT_GAP_PERIODS) -> None:
        self.period_s = period_s
        self.limit_s = gap_periods * period_s
        self.last_s: float | None = None
        self.gaps = 0
        self.max_gap_s = 0.0

    def sent(self, now: float) -> float | None:
        """One item went out at `now`; the gap before it when too long, else None."""
        last, self.last_s = self.last_s, now
        if last is None:
            return None
        gap = now - last
        self.max_gap_s = max(self.max_gap_s, gap)
        if gap <= self.limit_s:
            return None
        self.gaps += 1
        return gap

    def reset(self) -> None:
        """The stream paused on purpose (on-board commander flying): no gap to count."""
        self.last_s = None


STACK_AFTER_S = 2.0  # a stall this long logs the loop thread's stack


class LoopWatchdog(threading.Thread):
    """Notices, from outside the event loop, that it has not run for `threshold_s`."""

    def __init__(
        self,
        monitor: StallMonitor,
        *,
        clock: Callable[[], float] = time.monotonic,
        period_s: float = BEAT_PERIOD_S,
        on_stall: Callable[[float], None] | None = None,
    ) -> None:
        super().__init__(name="falconryd-loop-watchdog", daemon=True)
        self.monitor = monitor
        self.clock = clock
        self.period_s = period_s
        self.on_stall = on_stall
        self.seen = 0  # stalls this thread saw while they lasted
        self.loop_thread_id = threading.get_ident()  # built on the loop's thread
        self._stop_event = threading.Event()

    def run(self) -> None:
        in_stall = stack_logged = False
        while not self._stop_event.wait(self.period_s):
            stalled = self.monitor.stalled_for(self.clock())
            if stalled > self.monitor.threshold_s and not in_stall:
                in_stall, stack_logged = True, False
                self.seen += 1
                log.warning(
                    "event loop not running for %.0f ms (watchdog thread), at %s",
                    stalled * 1e3,
                    self.loop_where(),
                )
                if self.on_stall is not None:
                    self.on_stall(stalled)
            elif stalled <= self.monitor.threshold_s:
                in_stall = False
            if in_stall and not stack_logged and stalled > STACK_AFTER_S:
                stack_logged = True
                log.warning(
                    "event loop stuck for %.1f s, in:\n%s", stalled, self.loop_stack().rstrip()
                )

    def loop_where(self, depth: int = 3) -> str:
        """The loop thread's innermost `depth` frames on one line, innermost first: where a
        short stall is spent (a blocking write, a lazy import), cheap enough for every stall."""
        frame = sys._current_frames().get(self.loop_thread_id)
        if frame is None:
            return "(no frame)"
        where = [
            f"{f.f_code.co_filename.rsplit('/', 1)[-1]}:{lineno} {f.f_code.co_name}"
            for f, lineno in traceback.walk_stack(frame)
        ][:depth]
        return " < ".join(where)

    def loop_stack(self) -> str:
        """Where the loop thread is right now (its Python stack, innermost last), then every
        other thread's: the one holding the interpreter may be the reason."""
        frames = sys._current_frames()
        names = {t.ident: t.name for t in threading.enumerate()}
        order = sorted(frames, key=lambda ident: ident != self.loop_thread_id)
        parts = []
        for ident in order:
            if ident == threading.get_ident():
                continue  # this watchdog thread itself
            head = "loop thread" if ident == self.loop_thread_id else names.get(ident, ident)
            parts.append(f"--- {head}:\n" + "".join(traceback.format_stack(frames[ident])))
        return "".join(parts) or "(no frame)\n"

    def stop(self) -> None:
        self._stop_event.set()
