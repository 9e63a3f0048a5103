"""The Flapper's battery: a 2S LiPo whose voltage sags with the current drawn and falls with
the charge used. Sans-IO: `draw(current_a, dt)` uses charge, `voltage(current_a)` reads it.

Terminal voltage = cells × open-circuit voltage(state of charge) − current × internal
resistance. The open-circuit curve is a generic LiPo discharge curve (flat 3.7–3.9 V
plateau, a knee below 10 %); resistance and currents are set so that a hover at full
charge reads ≈ 7.9 V (the voltage the Flapper's hover PWM was recorded at) and a hover
from full charge reaches the firmware's low threshold (6.4 V) after ≈ 5.4 min and its
critical one (6.0 V) after ≈ 5.6 min: the Nimble+'s 5–6 min flight (the capacity and
currents are assumptions that give that figure, not measurements).
"""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass

# (state of charge, open-circuit volts per cell), a generic LiPo curve.
OCV_CURVE: tuple[tuple[float, float], ...] = (
    (0.00, 3.00),
    (0.03, 3.20),
    (0.05, 3.32),
    (0.10, 3.55),
    (0.20, 3.68),
    (0.30, 3.73),
    (0.40, 3.77),
    (0.50, 3.81),
    (0.60, 3.86),
    (0.70, 3.92),
    (0.80, 4.00),
    (0.90, 4.09),
    (1.00, 4.20),
)
_SOC = tuple(x for x, _ in OCV_CURVE)


def open_circuit_v(soc: float) -> float:
    """Open-circuit volts of one cell at state of charge `soc` (0–1, clamped)."""
    soc = min(max(soc, 0.0), 1.0)
    i = max(1, bisect_left(_SOC, soc))
    (x0, y0), (x1, y1) = OCV_CURVE[i - 1], OCV_CURVE[i]
    return y0 + (y1 - y0) * (soc - x0) / (x1 - x0)


@dataclass
class LipoParams:
    """A 2S pack of the Nimble+'s size."""

    cells: int = 2
    capacity_mah: float = 300.0
    internal_ohm: float = 0.21  # whole pack: a hover at full charge sags 8.4 → 7.9 V
    hover_current_a: float = 2.4  # flapping at hover thrust
    idle_current_a: float = 0.15  # electronics and radio, motors off


class Lipo:
    """State of charge and terminal voltage of one pack."""

    def __init__(self, params: LipoParams | None = None, charge: float = 1.0) -> None:
        self.params = params or LipoParams()
        self.soc = min(max(float(charge), 0.0), 1.0)
        self.current_a = self.params.idle_current_a

    def draw(self, current_a: float, dt: float) -> None:
        """Draw `current_a` for `dt` seconds."""
        self.current_a = max(current_a, 0.0)
        used = self.current_a * dt / 3.6 / self.params.capacity_mah  # A·s → mAh → fraction
        self.soc = max(0.0, self.soc - used)

    def voltage(self, current_a: float | None = None) -> float:
        """Terminal volts under `current_a` (default: the last current drawn)."""
        p = self.params
        i = self.current_a if current_a is None else current_a
        return p.cells * open_circuit_v(self.soc) - i * p.internal_ohm

    def flapping_current(self, thrust_ratio: float) -> float:
        """Current at `thrust_ratio` = actuator PWM / hover PWM (power ∝ thrust^1.5)."""
        p = self.params
        return p.idle_current_a + p.hover_current_a * max(thrust_ratio, 0.0) ** 1.5
