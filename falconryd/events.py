"""What happened, as typed records: the Station returns them, the drivers record them.

The core decides and says what it did; it never writes a log. Each record
knows its `/events` form (`as_dict`, the flight log's and `status`'s JSON);
`flightlog.records` maps records to flight-log channels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from falconryd.scene import MocapFrame, Scene
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, Telemetry


def _finite(x: float | None) -> float | None:
    return x if x is None or math.isfinite(x) else None


@dataclass(frozen=True, slots=True)
class StateChanged:
    """The flight state machine moved (`event` fired in `prev`)."""

    t: float
    state: str
    prev: str
    event: str

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "state", "state": self.state, "prev": self.prev,
                "event": self.event}  # fmt: skip


@dataclass(frozen=True, slots=True)
class GestureChanged:
    """The gesture reading changed."""

    t: float
    gesture: str
    d: float | None
    d_rate: float | None
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "gesture", "gesture": self.gesture, "d": _finite(self.d),
                "d_rate": _finite(self.d_rate), "reason": self.reason}  # fmt: skip


@dataclass(frozen=True, slots=True)
class SafetyIntervention:
    """The safety monitor changed a command or a failsafe took over."""

    t: float
    intervention: str
    reason: str
    value: float | None

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "safety", "intervention": self.intervention,
                "reason": self.reason, "value": _finite(self.value)}  # fmt: skip


@dataclass(frozen=True, slots=True)
class ActionSent:
    """A discrete radio action went to the protocol (after the gate)."""

    t: float
    action: RadioAction

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "action", "action": self.action.kind.value}


@dataclass(frozen=True, slots=True)
class CommandHandled:
    """An operator command and the reply it got."""

    t: float
    command: str
    ok: bool
    state: str
    prev: str
    error: str | None = None

    def reply(self) -> dict[str, Any]:
        out: dict[str, Any] = {"ok": self.ok, "command": self.command, "state": self.state,
                               "prev": self.prev}  # fmt: skip
        if self.error is not None:
            out["error"] = self.error
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "command", **self.reply()}


@dataclass(frozen=True, slots=True)
class RadioError:
    """A command the radio protocol refused to encode (dropped; nothing was sent)."""

    t: float
    what: str
    error: str

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "radio_error", "what": self.what, "error": self.error}


@dataclass(frozen=True, slots=True)
class VehicleRefused:
    """The vehicle refused, or never acknowledged, a command or parameter write of ours.

    The radio protocol makes it (`take_refusals`); the Station records it and, when it
    carried a flight action, hands that to the Pilot as a failure (never a success).
    """

    t: float
    request: str  # what was asked, by its wire name: "MAV_CMD_NAV_LAND", "PARAM_SET MPC_TKO_SPEED"
    action: ActionKind | None  # the flight action it carried (None: a mode change, a parameter)
    result: str | None  # the vehicle's answer ("MAV_RESULT_DENIED"); None: no answer at all
    reason: str  # one line for the operator

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "vehicle_refused", "request": self.request,
                "action": self.action.value if self.action is not None else None,
                "result": self.result, "reason": self.reason}  # fmt: skip


@dataclass(frozen=True, slots=True)
class ShutdownBegun:
    """SIGTERM (or a failed task): the one landing path began."""

    t: float
    reason: str

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "shutdown", "reason": self.reason}


@dataclass(frozen=True, slots=True)
class UserChanged:
    """`falconryd user set`: the new user block (arm length, heights, source; user.py)."""

    t: float
    user: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": "user", **self.user}


# Samples: the flight log's per-frame and per-tick channels (not in `recent_events`).


@dataclass(frozen=True, slots=True)
class FrameSample:
    """A mocap frame the tracker took, and the body names of its ids."""

    t: float
    frame: MocapFrame
    names_by_id: dict[int, str]


@dataclass(frozen=True, slots=True)
class SceneSample:
    t: float
    scene: Scene


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    t: float
    telemetry: Telemetry


@dataclass(frozen=True, slots=True)
class SetpointSample:
    """A setpoint as sent (after the gate)."""

    t: float
    setpoint: Setpoint


@dataclass(frozen=True, slots=True)
class ReferenceSample:
    """The planner's reference (p, v, a) at a setpoint."""

    t: float
    reference: tuple[Any, Any, Any]
    planner: str


FlightEvent = (
    StateChanged
    | GestureChanged
    | SafetyIntervention
    | ActionSent
    | CommandHandled
    | RadioError
    | VehicleRefused
    | ShutdownBegun
    | UserChanged
)
Sample = FrameSample | SceneSample | TelemetrySample | SetpointSample | ReferenceSample
Record = FlightEvent | Sample
