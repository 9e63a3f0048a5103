"""What the core and the drone say to each other: setpoints and actions down, telemetry up.

The neutral vocabulary of the pipe: the core, the safety gate and every radio
protocol import it, and it imports none of them. Everything is in the world
frame (Z up, metres, rad); backends translate to their wire format (CRTP
degrees, MAVLink NED) at their edge.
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


@dataclass(slots=True)
class Telemetry:
    """What a radio protocol knows of its vehicle and link, for `status` and the safety monitor."""

    connected: bool = False
    last_rx_s: float | None = None  # loop time of the last datagram from the vehicle
    link_quality: float | None = None  # 0..1 where the link reports it
    # The vehicle's answers to what we send (CRTP supervisor replies, MAVLink TIMESYNC/ACKs):
    # the uplink's health, which incoming telemetry alone cannot show.
    last_ack_s: float | None = None
    ack_quality: float | None = None  # 0..1, share of our probes answered (recent)
    rtt_s: float | None = None  # the link's probe round trip, high percentile (radio.round_trip)
    # A LAND sent and not yet acknowledged by the vehicle (MAVLink: its COMMAND_ACK); always
    # False where the backend has no such answer (CRTP). The land's clock starts once it is.
    land_unconfirmed: bool = False
    battery_v: float | None = None
    state: str = "disconnected"  # backend-specific words: "disarmed", "armed", "flying", "locked"
    position: Vec | None = None  # the vehicle's own position estimate, world frame
    counters: dict[str, int] = field(default_factory=dict)  # setpoints_sent, poses_sent, ...
    last_error: str | None = None

    def age(self, now: float) -> float:
        """Seconds since anything was heard from the vehicle (inf if never)."""
        return float("inf") if self.last_rx_s is None else now - self.last_rx_s

    def ack_age(self, now: float) -> float:
        """Seconds since the vehicle last answered a request of ours (inf if never)."""
        return float("inf") if self.last_ack_s is None else now - self.last_ack_s
