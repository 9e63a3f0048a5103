"""The flight state machine: one transition table (in the style of h11's `_state.py`).

Every legal move is one row of `TRANSITIONS`; anything else raises
`FlightError` naming the event and the state, and leaves the state as it was.
The machine only decides *which* state follows; what to send to the drone
on entering a state is the Pilot's business.

After a palm landing (LANDED_ON_PALM) the motors are off and the drone
stays on the palm until the operator says `start` (relaunch from the palm:
TAKEOFF, then STAY above it) or `stop`/`land` (end of flight: IDLE,
disarmed). A gesture does not relaunch it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from falconryd.errors import FalconrydError


class FlightError(FalconrydError):
    """An event that is not legal in the current state."""

    def __init__(self, event: str, state: FlightState) -> None:
        self.event, self.state = event, state
        legal = ", ".join(sorted(legal_events(state))) or "none"
        super().__init__(
            f"event {event!r} is not allowed in state {state.value!r} (allowed: {legal})"
        )


class FlightState(enum.Enum):
    IDLE = "idle"  # on the ground, disarmed
    TAKEOFF = "takeoff"  # on-board high-level commander climbing
    STAY = "stay"  # airborne, holding (arm bent)
    APPROACH = "approach"  # airborne, approaching the palm (arm stretched)
    FINAL = "final"  # over the palm, descending onto it
    LANDED_ON_PALM = "landed_on_palm"  # touched down, motors off
    LANDING = "landing"  # to the ground: `stop` at the takeoff point, `land` in place
    FAILSAFE = "failsafe"  # a safety action is in force
    ESTOP = "estop"  # emergency stop, latched until `reset`
    HALTED = "halted"  # a fault ended the flight (link lost, a command failed): down, `reset`


class Event(enum.Enum):
    # operator commands
    START = "start"
    STOP = "stop"
    LAND = "land"
    ESTOP = "estop"
    RESET = "reset"
    # from the flight itself
    AIRBORNE = "airborne"  # takeoff complete
    STRETCH = "stretch"  # gesture APPROACH
    BEND = "bend"  # gesture STAY
    ALIGNED = "aligned"  # over the palm, ready to descend
    MISALIGNED = "misaligned"  # the palm moved away during the descent
    TOUCHDOWN = "touchdown"  # resting on the palm
    LANDED = "landed"  # on the ground
    FAULT = "fault"  # a safety action (brake, land in place, hold) took over
    RECOVERED = "recovered"  # the fault cleared
    HALT = "halt"  # down after a fault that needs the operator (no flight resumes by itself)


OPERATOR_COMMANDS = frozenset({"start", "stop", "land", "estop", "reset"})

S, E = FlightState, Event
_AIRBORNE = (S.TAKEOFF, S.STAY, S.APPROACH, S.FINAL)

TRANSITIONS: dict[tuple[FlightState, Event], FlightState] = {
    (S.IDLE, E.START): S.TAKEOFF,
    (S.TAKEOFF, E.AIRBORNE): S.STAY,
    (S.STAY, E.STRETCH): S.APPROACH,
    (S.APPROACH, E.BEND): S.STAY,
    (S.APPROACH, E.ALIGNED): S.FINAL,
    (S.FINAL, E.BEND): S.STAY,
    (S.FINAL, E.MISALIGNED): S.APPROACH,
    (S.FINAL, E.TOUCHDOWN): S.LANDED_ON_PALM,
    (S.LANDED_ON_PALM, E.START): S.TAKEOFF,
    (S.LANDED_ON_PALM, E.STOP): S.IDLE,
    (S.LANDED_ON_PALM, E.LAND): S.IDLE,
    (S.LANDING, E.LAND): S.LANDING,  # a `stop` return turned into landing in place
    (S.LANDING, E.LANDED): S.IDLE,
    (S.LANDING, E.FAULT): S.FAILSAFE,
    (S.FAILSAFE, E.FAULT): S.FAILSAFE,  # escalation (brake → land in place)
    (S.FAILSAFE, E.RECOVERED): S.STAY,
    (S.FAILSAFE, E.LANDED): S.IDLE,
    (S.FAILSAFE, E.STOP): S.LANDING,
    (S.FAILSAFE, E.LAND): S.LANDING,
    (S.ESTOP, E.RESET): S.IDLE,
    (S.LANDING, E.HALT): S.HALTED,
    (S.FAILSAFE, E.HALT): S.HALTED,
    (S.HALTED, E.RESET): S.IDLE,
}
for _s in _AIRBORNE:
    TRANSITIONS[(_s, E.STOP)] = S.LANDING
    TRANSITIONS[(_s, E.LAND)] = S.LANDING
    TRANSITIONS[(_s, E.FAULT)] = S.FAILSAFE
for _s in FlightState:
    if _s is not S.ESTOP:
        TRANSITIONS[(_s, E.ESTOP)] = S.ESTOP


def legal_events(state: FlightState) -> set[str]:
    """The events accepted in `state`."""
    return {e.value for (s, e) in TRANSITIONS if s is state}


@dataclass(frozen=True, slots=True)
class Transition:
    prev: FlightState
    event: Event
    state: FlightState


class FlightMachine:
    """Holds the current state; `handle(event)` moves it by the table or raises."""

    def __init__(self, state: FlightState = FlightState.IDLE) -> None:
        self.state = state

    def can(self, event: Event | str) -> bool:
        """True when `event` is legal now."""
        try:
            ev = Event(event) if isinstance(event, str) else event
        except ValueError:
            return False
        return (self.state, ev) in TRANSITIONS

    def handle(self, event: Event | str) -> Transition:
        """Apply `event`; FlightError (state unchanged) if it is not legal here."""
        try:
            ev = Event(event) if isinstance(event, str) else event
        except ValueError:
            raise FlightError(str(event), self.state) from None
        nxt = TRANSITIONS.get((self.state, ev))
        if nxt is None:
            raise FlightError(ev.value, self.state)
        t = Transition(self.state, ev, nxt)
        self.state = nxt
        return t


# Operator words for each state, for refusals ("cannot start: the drone is flying (approach)").
_STATE_WORDS: dict[FlightState, str] = {
    S.IDLE: "the drone is on the ground, disarmed",
    S.TAKEOFF: "the drone is taking off",
    S.STAY: "the drone is flying (holding)",
    S.APPROACH: "the drone is flying (approaching the palm)",
    S.FINAL: "the drone is landing on the palm",
    S.LANDED_ON_PALM: "the drone is on the palm",
    S.LANDING: "the drone is landing",
    S.FAILSAFE: "a failsafe is in force",
    S.ESTOP: "the emergency stop is latched: `reset` first",
    S.HALTED: "a fault ended the flight: check the drone, then `reset`",
}
_COMMAND_HINT = {
    "start": "take off",
    "stop": "fly back and land",
    "land": "land",
    "reset": "reset",
    "estop": "emergency-stop",
}


def refusal(command: str, state: FlightState) -> str:
    """Why `command` is refused in `state`, in one line of the operator's words."""
    legal = sorted(e for e in legal_events(state) if e in OPERATOR_COMMANDS)
    what = _COMMAND_HINT.get(command, command)
    return (
        f"cannot {what} now: {_STATE_WORDS.get(state, state.value)}"
        f" (possible now: {', '.join(legal) or 'nothing'})"
    )
