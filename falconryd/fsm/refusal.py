"""A refused operator command, said in the operator's words.

The flight machine refuses an illegal event by naming the event, the state and the
legal events (`FlightError`): right for a log, wrong for the person at the CLI, who
never sent `airborne` or `fault`. `operator_refusal` says why *this* command cannot
be done *now* and which commands can.
"""

from __future__ import annotations

from falconryd.fsm.flight import OPERATOR_COMMANDS, FlightState, legal_events

S = FlightState

# What the drone is doing, as the operator sees it.
_DOING = {
    S.IDLE: "the drone is on the ground, disarmed",
    S.TAKEOFF: "the drone is taking off",
    S.STAY: "the drone is flying (holding)",
    S.APPROACH: "the drone is flying toward the palm",
    S.FINAL: "the drone is landing on the palm",
    S.LANDED_ON_PALM: "the drone is resting on the palm, motors off",
    S.LANDING: "the drone is landing",
    S.FAILSAFE: "a safety action has control of the drone",
    S.ESTOP: "the emergency stop is latched",
    S.HALTED: "a problem ended the flight (status says which)",
}

# What each command does (docs/operator.md, "Flying").
_DOES = {
    "start": "take off",
    "stop": "fly back and land at the takeoff point",
    "land": "land where it is",
    "estop": "cut the motors",
    "reset": "clear the emergency stop",
}

# Why, for the refusals an operator meets most, beyond "not now".
_WHY = {
    ("start", S.TAKEOFF): "it is already flying",
    ("start", S.STAY): "it is already flying",
    ("start", S.APPROACH): "it is already flying",
    ("start", S.FINAL): "it is already flying",
    ("start", S.LANDING): "wait until it is down",
    ("start", S.FAILSAFE): "wait until the problem clears or the drone is down",
    ("start", S.ESTOP): "`reset` it first",
    ("start", S.HALTED): "check the drone, then `reset`",
    ("stop", S.IDLE): "it is not flying",
    ("land", S.IDLE): "it is not flying",
    ("reset", S.IDLE): "there is no emergency stop to clear",
    ("estop", S.ESTOP): "the motors are already off",
}


def operator_refusal(command: str, state: FlightState) -> str:
    """One sentence: why `command` is refused in `state`, and what the operator can do."""
    doing = _DOING.get(state, f"the drone is {state.value}")
    if command not in OPERATOR_COMMANDS:
        known = ", ".join(sorted(OPERATOR_COMMANDS))
        return f"unknown command {command!r}: the commands are {known}"
    why = _WHY.get((command, state))
    head = f"cannot {command} now: {doing}" + (f"; {why}" if why else "")
    can = [c for c in ("start", "stop", "land", "reset", "estop") if c in legal_events(state)]
    if not can:
        return head
    return head + ". Possible now: " + "; ".join(f"{c} ({_DOES[c]})" for c in can)
