"""The battery watch: the drone's reported voltage, low-pass filtered, against the thresholds.

Sans-IO: `update(volts, now)` on every tick. The filter (first order, time constant
`safety.battery_filter_s`) rejects the sag of a thrust burst; *low* counts only once
the filtered voltage has stayed below `battery_low_v` for `battery_hold_s` (as the
firmware's DEFAULT_BAT_LOW_DURATION_TO_TRIGGER_SEC); *critical* counts as soon as the
filtered voltage is below `battery_critical_v`. Once reached, a level is latched for
the session: a resting pack recovers a few tenths of a volt, and that is not charge.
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

    def update(self, volts: float | None, now: float) -> str:
        """Feed one reading (None or non-finite: ignored); the level after it."""
        if volts is None or not math.isfinite(volts) or volts <= 0:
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
        fv = self.filtered_v
        return {"filtered_v": None if fv is None else round(fv, 3), "level": self.level}
