"""The flight state machine: one transition table (in the style of h11's `_state.py`).

Every legal move is one row of `TRANSITIONS`; anything else raises
`FlightError` naming the event and the state, and leaves the state as it was.
Every state has one row of `ROWS`: whether the drone may be in the air,
which planner mode the PC flies it in, the radio actions sent on entering
it, the event SIGTERM fires in it and its `rules` — what each tick checks,
in order: the first rule whose `Guard` holds fires its event (or does its
`Act`), and nothing after it is checked that tick. Guards are named here and
evaluated by the Pilot, which interprets the rows; no other module keeps its
own set of states or its own transition conditions.

After a palm landing (LANDED_ON_PALM) the motors are off and the drone
stays on the palm until the operator says `start` (relaunch from the palm:
TAKEOFF, then STAY above it) or `stop`/`land` (end of flight: IDLE,
disarmed). A gesture does not relaunch it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from falconryd.errors import FalconrydError
from falconryd.planner.domains import Mode
from falconryd.setpoint import ActionKind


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


A = ActionKind


class Guard(enum.Enum):
    """A condition a tick checks; the Pilot evaluates each (`Pilot.guards`)."""

    TAKEOFF_CONFIRMED = "takeoff_confirmed"  # the climb is over, the vehicle flies, mocap agrees
    TAKEOFF_OVERDUE = "takeoff_overdue"  # still not confirmed well after the climb should end
    STRETCHED = "stretched"  # the gesture says approach, nothing forces STAY, the hover settled
    NOT_STRETCHED = "not_stretched"  # the gesture no longer says approach (or STAY is forced)
    ALIGNED = "aligned"  # over the palm, at the hover point's height
    TOUCHED_DOWN = "touched_down"  # resting on the palm
    MISALIGNED = "misaligned"  # off the palm: out of the corridor, or low beside it
    RETURNED = "returned"  # `stop`'s return leg is over (at the takeoff point, or too long)
    RETURNING = "returning"  # `stop`'s return leg still flies
    LAND_UNCONFIRMED = "land_unconfirmed"  # the last on-board land failed: time to ask again
    DOWN_AFTER_FAULT = "down_after_fault"  # landed, after a fault that needs the operator
    DOWN = "down"  # the on-board land is over: on the ground


class Act(enum.Enum):
    """What a rule does instead of firing an event (the Pilot performs it)."""

    FAIL_TAKEOFF = "fail_takeoff"  # a fault: land in place slowly, end HALTED
    LAND_IN_PLACE = "land_in_place"  # hand over to the on-board land where the drone is
    LAND_AGAIN = "land_again"  # send the on-board land again (slowly)


@dataclass(frozen=True, slots=True)
class Rule:
    """When `guard` holds: fire `event`, or do `act`; neither: nothing more this tick."""

    guard: Guard
    event: Event | None = None
    act: Act | None = None


G = Guard
# On the way down (LANDING, FAILSAFE) once the on-board land was sent.
_LANDING_DOWN = (
    Rule(G.LAND_UNCONFIRMED, act=Act.LAND_AGAIN),
    Rule(G.DOWN_AFTER_FAULT, E.HALT),
    Rule(G.DOWN, E.LANDED),
)


@dataclass(frozen=True, slots=True)
class StateRow:
    """What a flight state means beyond its transitions (interpreted by the Pilot)."""

    airborne: bool  # the drone may be off the ground: faults are checked, the daemon lands it
    planner: Mode | None = None  # the planner's mode while the PC flies this state
    on_entry: tuple[ActionKind, ...] = ()  # radio actions sent on entering the state
    quiet_after: frozenset[FlightState] = frozenset()  # entering from these sends no on_entry
    on_shutdown: Event | None = None  # what SIGTERM fires here (None: nothing to land)
    rules: tuple[Rule, ...] = ()  # checked each tick, in order; the first that holds wins


ROWS: dict[FlightState, StateRow] = {
    # After ESTOP the motors are latched off on board: `reset` sends nothing.
    S.IDLE: StateRow(
        False, on_entry=(A.STOP_MOTORS, A.DISARM), quiet_after=frozenset({S.ESTOP, S.HALTED})
    ),
    S.TAKEOFF: StateRow(
        True,
        on_entry=(A.ARM, A.TAKEOFF),
        on_shutdown=E.LAND,
        rules=(
            Rule(G.TAKEOFF_CONFIRMED, E.AIRBORNE),
            Rule(G.TAKEOFF_OVERDUE, act=Act.FAIL_TAKEOFF),
        ),
    ),
    S.STAY: StateRow(True, Mode.STAY, on_shutdown=E.LAND, rules=(Rule(G.STRETCHED, E.STRETCH),)),
    # APPROACH plans BRAKE instead while the gesture detector anticipates a bend.
    S.APPROACH: StateRow(
        True,
        Mode.APPROACH,
        on_shutdown=E.LAND,
        rules=(Rule(G.NOT_STRETCHED, E.BEND), Rule(G.ALIGNED, E.ALIGNED)),
    ),
    S.FINAL: StateRow(
        True,
        Mode.FINAL,
        on_shutdown=E.LAND,
        rules=(
            Rule(G.NOT_STRETCHED, E.BEND),
            Rule(G.TOUCHED_DOWN, E.TOUCHDOWN),
            Rule(G.MISALIGNED, E.MISALIGNED),
        ),
    ),
    S.LANDED_ON_PALM: StateRow(False, on_entry=(A.STOP_MOTORS,), on_shutdown=E.LAND),
    # `stop` flies back to the takeoff point (GOTO) before the on-board land; already
    # landing, SIGTERM has nothing to add.
    S.LANDING: StateRow(
        True,
        Mode.GOTO,
        rules=(Rule(G.RETURNED, act=Act.LAND_IN_PLACE), Rule(G.RETURNING), *_LANDING_DOWN),
    ),
    S.FAILSAFE: StateRow(True, on_shutdown=E.LAND, rules=_LANDING_DOWN),
    S.ESTOP: StateRow(False, on_entry=(A.EMERGENCY_STOP,)),
    # A fault ended the flight (link lost, a command failed): down, motors off, `reset` needed.
    S.HALTED: StateRow(False, on_entry=(A.STOP_MOTORS, A.DISARM)),
}
AIRBORNE_STATES = frozenset(s for s, row in ROWS.items() if row.airborne)
GROUND_STATES = frozenset(s for s, row in ROWS.items() if not row.airborne)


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
