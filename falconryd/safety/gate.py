"""The gate: the last stage before the radio. Every setpoint and every action passes here.

Setpoints go through the safety monitor's filter (speed clamp, keep-out,
fence, corridor). Actions that make the drone safer (LAND, STOP_MOTORS,
DISARM, EMERGENCY_STOP) always pass unchanged; an action that moves it
(TAKEOFF, GOTO) is kept inside the geofence: a takeoff height above the
fence ceiling and a GOTO target outside the fence are clamped, and the
intervention is named. Nothing is refused here: a refused TAKEOFF would
leave the flight state machine believing in a climb that never happened;
the Pilot's fault checks own the decisions to abort.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from falconryd.config import Config
from falconryd.events import SafetyIntervention
from falconryd.safety.monitor import SafetyMonitor
from falconryd.scene import Scene
from falconryd.setpoint import ActionKind, RadioAction, Setpoint

SAFE_ACTIONS = frozenset(
    {ActionKind.LAND, ActionKind.STOP_MOTORS, ActionKind.DISARM, ActionKind.EMERGENCY_STOP}
)
# A takeoff or GOTO stays this far inside the fence (m): the firmware overshoots a little.
FENCE_MARGIN_M = 0.05


class Gate:
    """Filters commands on their way to the radio protocol (see the module docstring)."""

    def __init__(self, cfg: Config, monitor: SafetyMonitor) -> None:
        self.monitor = monitor
        fence = cfg.safety.fence
        self.lo = np.array(fence.min_m, dtype=float) + FENCE_MARGIN_M
        self.hi = np.array(fence.max_m, dtype=float) - FENCE_MARGIN_M
        self.actions_seen = 0
        self.actions_changed = 0

    def setpoint(self, sp: Setpoint | None, scene: Scene, now: float) -> Setpoint | None:
        """The setpoint to send (the monitor counts and reports what it changed)."""
        return self.monitor.filter(sp, scene, now)

    def action(self, a: RadioAction, now: float) -> tuple[RadioAction, list[SafetyIntervention]]:
        """The action to send, and the interventions that changed it."""
        self.actions_seen += 1
        if a.kind in SAFE_ACTIONS or a.kind is ActionKind.ARM:
            return a, []
        out = a
        notes: list[SafetyIntervention] = []
        if a.kind is ActionKind.TAKEOFF and a.height_m > self.hi[2]:
            out = dataclasses.replace(a, height_m=float(self.hi[2]))
            notes.append(
                SafetyIntervention(now, "fence", "takeoff height above the fence", a.height_m)
            )
        if a.kind is ActionKind.GOTO and a.position is not None:
            p = np.asarray(a.position, dtype=float)
            clamped = np.clip(p, self.lo, self.hi)
            if not np.array_equal(clamped, p):
                out = dataclasses.replace(a, position=clamped)
                notes.append(
                    SafetyIntervention(
                        now, "fence", "GOTO target outside the fence",
                        float(np.linalg.norm(clamped - p)),
                    )
                )  # fmt: skip
        if notes:
            self.actions_changed += 1
        return out, notes
