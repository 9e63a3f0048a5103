"""The battery watch: the drone's reported voltage, low-pass filtered, against the thresholds.

Sans-IO: `update(volts, now)` on every tick. The filter (first order, time constant
`safety.battery_filter_s`) rejects the sag of a thrust burst; *low* counts only once
the filtered voltage has stayed below `battery_low_v` for `battery_hold_s` (as the
firmware's DEFAULT_BAT_LOW_DURATION_TO_TRIGGER_SEC); *critical* counts as soon as the
filtered voltage is below `battery_critical_v`. Once reached, a level is latched: a
resting pack recovers a few tenths of a volt, and that is not charge.

Only a battery swap clears the latch: the link drops with the drone on the ground (the
pack is unplugged), comes back, and the pack then reads at least `swap_v` — the
take-off threshold `preflight.min_battery_v`, and `SWAP_MARGIN_V` above low; a flat pack
at rest stays well below it — for `battery_hold_s`, the drone still on the ground. A
link drop in the air, or a take-off before the hold is over, clears nothing.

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
SWAP_MARGIN_V = 0.5  # a new pack reads at least this far above the low threshold (V)


@dataclass
class BatteryWatch:
    low_v: float
    critical_v: float
    hold_s: float
    tau_s: float
    swap_v: float = math.inf  # a latched level clears for a new pack reading this (see above)
    filtered_v: float | None = None
    level: str = OK
    _t: float | None = None
    _below_low_since: float | None = None
    _swap_pending: bool = False  # the link dropped on the ground: maybe a new pack
    _swap_since: float | None = None  # ... reading swap_v since then

    @classmethod
    def from_config(cls, cfg: Config) -> BatteryWatch:
        s = cfg.safety
        swap_v = max(cfg.preflight.min_battery_v, s.battery_low_v + SWAP_MARGIN_V)
        return cls(
            s.battery_low_v, s.battery_critical_v, s.battery_hold_s, s.battery_filter_s, swap_v
        )

    def link_dropped(self) -> None:
        """The link went down with the drone on the ground: the pack may be swapped. The
        filter starts again from the next reading (never averaging two packs)."""
        self._swap_pending = True
        self._swap_since = None
        self.filtered_v = self._t = None

    @property
    def below_low(self) -> bool:
        """The filtered voltage is below `low_v` now (the hold running, or low already)."""
        return self._below_low_since is not None

    def below_low_s(self, now: float) -> float | None:
        """How long the filtered voltage has been below `low_v` (None: it is not)."""
        return None if self._below_low_since is None else max(now - self._below_low_since, 0.0)

    def update(self, volts: float | None, now: float, landed: bool = False) -> str:
        """Feed one reading (None or non-finite: ignored); the level after it. `landed`:
        the drone is on the ground (a swap may clear a latched level only then).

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
        if self.level != OK and self._swap_pending:
            self._check_swap(v, now, landed)
        return self.level

    def _check_swap(self, v: float, now: float, landed: bool) -> None:
        """After a link drop on the ground: a new pack, held `hold_s`, clears the latch."""
        if not landed:
            self._swap_pending = False  # took off on the old latch: no swap to wait for
            self._swap_since = None
            return
        if v < self.swap_v:
            self._swap_since = None
            return
        self._swap_since = now if self._swap_since is None else self._swap_since
        if now - self._swap_since >= self.hold_s:
            self.level = OK
            self._swap_pending = False
            self._swap_since = None

    def status(self) -> dict[str, Any]:
        """For `status`: the filtered volts, the level, how long below low (at the last reading)."""
        fv = self.filtered_v
        below = None if self._t is None else self.below_low_s(self._t)
        return {
            "filtered_v": None if fv is None else round(fv, 3),
            "level": self.level,
            "below_low_s": None if below is None else round(below, 1),
        }
