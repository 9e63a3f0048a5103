"""The paper's planner, faithfully (§IV-D, eq. 6): the baseline.

Every Δt the goal P(t) = P_c(t − Δt) + k'·d — the drone's measured position
plus k' times the drone→target vector — is sent as a POSITION setpoint and
held until the next tick. Per domain: beyond r_v a constant-speed step;
in domain 3 the step runs along the circle of radius r_p; in domain 4, and
on STAY, the goal is frozen where the drone was. Nothing is added: no
feed-forward, no smoothing. The on-board position loop then lags the goal
by about 1/Kp (≈ 1 s), overshoots after STAY and ripples at the update rate,
as the paper measured.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from falconryd.config import Config
from falconryd.geometry import Vec, norm
from falconryd.planner.domains import (
    CIRCLE_DONE_M,
    Domain,
    Geometry,
    Mode,
    PlanInput,
    _angle_diff,
    _bearing,
    _on_circle,
    chest_yaw,
    final_target,
)
from falconryd.setpoint import Setpoint, SetpointKind


class PaperPlanner:
    """Stepped goal at the tick, held between ticks."""

    kind = "paper"

    def __init__(self, cfg: Config) -> None:
        self.geo = Geometry.from_config(cfg)
        self.descent_speed = cfg.planner.descent_speed_mps
        self.goal: Vec | None = None
        self.yaw = 0.0
        self.domain: Domain | None = None
        self._mode: Mode | None = None
        self._around = False

    def reset(self, p: Vec, v: Vec, now: float, yaw: float = 0.0) -> None:
        """Start from the drone's state (after takeoff, after a failsafe)."""
        self.goal = np.array(p, dtype=float)
        self.yaw = yaw
        self._mode = None
        self.domain = None

    def tick(self, inp: PlanInput, now: float) -> None:
        """The Δt update: compute and latch the new goal."""
        g = self.geo
        pc = inp.drone
        if inp.mode is Mode.BRAKE:
            inp = dataclasses.replace(inp, mode=Mode.APPROACH)  # no anticipation: nothing added
        first = inp.mode is not self._mode
        self._mode = inp.mode
        self.yaw = chest_yaw(pc, inp.chest, self.yaw)
        if inp.mode is Mode.STAY:
            # §V-C: "in the STAY state the drone maintained its current position".
            if first or self.goal is None:
                self.goal = pc.copy()
            self.domain = None
            return
        if inp.mode is Mode.GOTO:
            assert inp.goal is not None
            self.goal = pc + _capped(g.k_prime * (inp.goal - pc), g.far_speed * g.dt)
            return
        if inp.mode is Mode.FINAL:
            assert inp.palm is not None
            tgt = final_target(inp.palm)
            base = self.goal if (self.goal is not None and not first) else pc
            z = max(float(tgt[2]), float(base[2]) - self.descent_speed * g.dt)
            xy = pc + g.k_prime_near * (tgt - pc)
            self.goal = np.array([xy[0], xy[1], z])
            return
        assert inp.chest is not None and inp.palm is not None
        was = self.domain
        aim = g.aim(pc, inp.chest, inp.palm, inp.facing, self._around)
        self._around = aim.domain is Domain.AROUND
        self.domain = aim.domain
        if aim.domain is Domain.HOLD:
            if self.goal is None or first:
                self.goal = pc.copy()
            return  # domain 4: the goal stays where it was
        if aim.domain in (Domain.FAR, Domain.AROUND):
            # Domain 1: straight at constant speed: the goal advances one Δt's worth of
            # far_speed per tick (from the previous goal while in this domain, so the goal,
            # not the lagging drone, sets the pace).
            base = self.goal if (was is aim.domain and self.goal is not None) else pc
            self.goal = base + _capped(aim.target - base, g.far_speed * g.dt)
            return
        if aim.domain is Domain.WEBER or (aim.domain is Domain.CIRCLE and aim.target is aim.hover):
            # Eq. 6: P = P_c + k'·d.
            self.goal = pc + g.weber_k(aim.d) * (aim.hover - pc)
            return
        # Domain 3: a k' step of the remaining arc, on the circle of radius r_p.
        th_d = _bearing(pc, inp.chest)
        dth = _angle_diff(_bearing(inp.palm, inp.chest), th_d)
        if g.r_p * abs(dth) <= CIRCLE_DONE_M:
            self.goal = pc + g.weber_k(aim.d) * (aim.hover - pc)
            return
        z = float(pc[2]) + g.k_prime * (float(aim.hover[2]) - float(pc[2]))
        self.goal = _on_circle(inp.chest, g.r_p, th_d + g.weber_k(aim.d) * dth, z)

    def setpoint(self, drone: Vec, now: float, drone_yaw: float | None = None) -> Setpoint | None:
        """The latched goal (the same until the next tick)."""
        if self.goal is None:
            return None
        return Setpoint(SetpointKind.POSITION, position=self.goal.copy(), yaw_rad=self.yaw)

    def reference(self) -> tuple[Vec, Vec, Vec] | None:
        """(p, v, a) of the reference: the held goal, at rest."""
        if self.goal is None:
            return None
        return self.goal.copy(), np.zeros(3), np.zeros(3)


def _capped(step: Vec, limit: float) -> Vec:
    n = norm(step)
    if n <= limit or n == 0.0 or not math.isfinite(n):
        return step
    return step * (limit / n)
