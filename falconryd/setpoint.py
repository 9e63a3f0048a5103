"""What the core asks of the drone: streamed setpoints and discrete radio actions.

Everything is in the world frame (Z up, metres, rad). Backends translate to
their wire format (CRTP degrees, MAVLink NED) at their edge.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from falconryd.geometry import Vec

_ZERO = np.zeros(3)


class SetpointKind(enum.Enum):
    POSITION = "position"  # go to `position` (firmware position loop), `yaw_rad`
    VELOCITY = "velocity"  # fly `velocity` in the world frame, `yaw_rad` held by the backend
    HOVER = "hover"  # hold the current on-board estimate
    STOP = "stop"  # motors off (a streamed stop setpoint)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One streamed setpoint.

    `velocity` and `acceleration` are also carried with POSITION as
    feed-forward where a backend supports it (MAVLink does; the Crazyflie
    position setpoint does not).
    """

    kind: SetpointKind
    position: Vec = field(default_factory=lambda: _ZERO.copy())
    velocity: Vec = field(default_factory=lambda: _ZERO.copy())
    acceleration: Vec = field(default_factory=lambda: _ZERO.copy())
    yaw_rad: float = 0.0
    yaw_rate_rps: float = 0.0


class ActionKind(enum.Enum):
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"  # on-board high-level commander: climb to `height_m` over `duration_s`
    LAND = "land"  # on-board high-level commander: descend to `height_m` over `duration_s`
    GOTO = "goto"  # on-board high-level commander: `position`, `yaw_rad`, over `duration_s`
    STOP_MOTORS = "stop_motors"  # motors off now (after touchdown)
    EMERGENCY_STOP = "emergency_stop"  # supervisor emergency stop, latched on board


@dataclass(frozen=True, slots=True)
class RadioAction:
    """A discrete command to the drone (not streamed)."""

    kind: ActionKind
    height_m: float = 0.0
    duration_s: float = 0.0
    position: Vec | None = None
    yaw_rad: float = 0.0
