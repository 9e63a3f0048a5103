"""Refused commands are said in the operator's words, never as internal events."""

from __future__ import annotations

import re

import pytest

from falconryd.fsm.flight import OPERATOR_COMMANDS, TRANSITIONS, Event, FlightState
from falconryd.fsm.refusal import operator_refusal

INTERNAL = {e.value for e in Event} - OPERATOR_COMMANDS


def test_start_while_taking_off_is_one_plain_sentence() -> None:
    assert operator_refusal("start", FlightState.TAKEOFF) == (
        "cannot start now: the drone is taking off; it is already flying. Possible now: "
        "stop (fly back and land at the takeoff point); land (land where it is); "
        "estop (cut the motors)"
    )


@pytest.mark.parametrize("state", list(FlightState))
@pytest.mark.parametrize("command", sorted(OPERATOR_COMMANDS))
def test_every_refusal_names_no_internal_event_and_only_legal_commands(command, state) -> None:
    if (state, Event(command)) in TRANSITIONS:
        return  # not refused
    text = operator_refusal(command, state)
    assert text.startswith(f"cannot {command} now: ")
    words = {w.strip(".,;:()`'") for w in text.split()}
    assert not words & INTERNAL, (command, state, words & INTERNAL)
    offered = [c for c in OPERATOR_COMMANDS if re.search(rf"\b{c} \(", text)]
    assert all((state, Event(c)) in TRANSITIONS for c in offered), (command, state, offered)
    assert "state" not in text and "allowed:" not in text and "event" not in text


def test_specific_reasons() -> None:
    assert "`reset` it first" in operator_refusal("start", FlightState.ESTOP)
    assert "reset (clear the emergency stop)" in operator_refusal("start", FlightState.ESTOP)
    assert "it is not flying" in operator_refusal("land", FlightState.IDLE)
    assert "no emergency stop to clear" in operator_refusal("reset", FlightState.IDLE)
    assert operator_refusal("fly", FlightState.IDLE).startswith("unknown command 'fly'")
