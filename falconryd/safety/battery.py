"""The battery watch: the drone's reported voltage, low-pass filtered, against the thresholds.

Sans-IO: `update(volts, now)` on every tick. The filter (first order, time constant
`safety.battery_filter_s`) rejects the sag of a thrust burst; *low* counts only once
the filtered voltage has stayed below `battery_low_v` for `battery_hold_s` (as the
firmware's DEFAULT_BAT_LOW_DURATION_TO_TRIGGER_SEC); *critical* counts as soon as the
filtered voltage is below `battery_critical_v`. Once reached, a level is latched for
the session: a resting pack recovers a few tenths of a volt, and that is not charge.

While the hold runs (`below_low`: filtered below low, not yet held long enough) the
level is still *ok*, but the Pilot starts no new approach: the hold is there so that
a sag does not land the drone, not so that a pack that may be flat flies to a hand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from falconryd.config import Config

OK, LOW, CRITICAL = "ok", "low", "critical"


@dataclass
class BatteryWatch:
    low_v: float
    critical_v: float
    hold_s: float
    tau_s: float
    filtered_v: float | None = None
    level: str = OK
    _t: float | None = None
    _below_low_since: float | None = None

    @classmethod
    def from_config(cls, cfg: Config) -> BatteryWatch:
        s = cfg.safety
        return cls(s.battery_low_v, s.battery_critical_v, s.battery_hold_s, s.battery_filter_s)

    @property
    def below_low(self) -> bool:
        """The filtered voltage is below `low_v` now (the hold running, or low already)."""
        return self._below_low_since is not None

    def below_low_s(self, now: float) -> float | None:
        """How long the filtered voltage has been below `low_v` (None: it is not)."""
        return None if self._below_low_since is None else max(now - self._below_low_since, 0.0)

    def update(self, volts: float | None, now: float) -> str:
        """Feed one reading (None or non-finite: ignored); the level after it.

        A second reading at the same `now` is ignored: the Pilot feeds the watch on
        every tick (on the ground too) and the monitor's assessment of that tick reads
        it again; one tick is one sample of the filter.
        """
        if volts is None or not math.isfinite(volts) or volts <= 0 or now == self._t:
            return self.level
        if self.filtered_v is None or self._t is None:
            self.filtered_v = float(volts)
        else:
            dt = min(max(now - self._t, 0.0), 5.0)
            a = 1.0 if self.tau_s <= 0 else 1.0 - math.exp(-dt / self.tau_s)
            self.filtered_v += a * (float(volts) - self.filtered_v)
        self._t = now
        v = self.filtered_v
        if v < self.low_v:
            self._below_low_since = now if self._below_low_since is None else self._below_low_since
        else:
            self._below_low_since = None
        if v < self.critical_v:
            self.level = CRITICAL
        elif (
            self.level == OK
            and self._below_low_since is not None
            and now - self._below_low_since >= self.hold_s
        ):
            self.level = LOW
        return self.level

    def status(self) -> dict[str, Any]:
        """For `status`: the filtered volts, the level, how long below low (at the last reading)."""
        fv = self.filtered_v
        below = None if self._t is None else self.below_low_s(self._t)
        return {
            "filtered_v": None if fv is None else round(fv, 3),
            "level": self.level,
            "below_low_s": None if below is None else round(below, 1),
        }
