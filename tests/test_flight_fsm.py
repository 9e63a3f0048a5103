"""The flight state table: every (state, event) pair, legal and illegal."""

from __future__ import annotations

import pytest

from falconryd.errors import FalconrydError
from falconryd.fsm.flight import (
    TRANSITIONS,
    Event,
    FlightError,
    FlightMachine,
    FlightState,
    legal_events,
)

S, E = FlightState, Event

# The intended table, written out independently of the module's construction loops.
EXPECTED = {
    S.IDLE: {E.START: S.TAKEOFF, E.ESTOP: S.ESTOP},
    S.TAKEOFF: {
        E.AIRBORNE: S.STAY,
        E.STOP: S.LANDING,
        E.LAND: S.LANDING,
        E.FAULT: S.FAILSAFE,
        E.ESTOP: S.ESTOP,
    },
    S.STAY: {
        E.STRETCH: S.APPROACH,
        E.STOP: S.LANDING,
        E.LAND: S.LANDING,
        E.FAULT: S.FAILSAFE,
        E.ESTOP: S.ESTOP,
    },
    S.APPROACH: {
        E.BEND: S.STAY,
        E.ALIGNED: S.FINAL,
        E.STOP: S.LANDING,
        E.LAND: S.LANDING,
        E.FAULT: S.FAILSAFE,
        E.ESTOP: S.ESTOP,
    },
    S.FINAL: {
        E.BEND: S.STAY,
        E.MISALIGNED: S.APPROACH,
        E.TOUCHDOWN: S.LANDED_ON_PALM,
        E.STOP: S.LANDING,
        E.LAND: S.LANDING,
        E.FAULT: S.FAILSAFE,
        E.ESTOP: S.ESTOP,
    },
    S.LANDED_ON_PALM: {E.START: S.TAKEOFF, E.STOP: S.IDLE, E.LAND: S.IDLE, E.ESTOP: S.ESTOP},
    S.LANDING: {
        E.LAND: S.LANDING,
        E.LANDED: S.IDLE,
        E.HALT: S.HALTED,
        E.FAULT: S.FAILSAFE,
        E.ESTOP: S.ESTOP,
    },
    S.FAILSAFE: {
        E.FAULT: S.FAILSAFE,
        E.RECOVERED: S.STAY,
        E.LANDED: S.IDLE,
        E.HALT: S.HALTED,
        E.STOP: S.LANDING,
        E.LAND: S.LANDING,
        E.ESTOP: S.ESTOP,
    },
    S.ESTOP: {E.RESET: S.IDLE},
    # down after a fault that needs the operator: only `reset` (or `estop`) leaves it
    S.HALTED: {E.RESET: S.IDLE, E.ESTOP: S.ESTOP},
}

PAIRS = [(s, e) for s in FlightState for e in Event]


def test_table_is_exactly_the_intended_one():
    got = {(s, e): n for (s, e), n in TRANSITIONS.items()}
    want = {(s, e): n for s, row in EXPECTED.items() for e, n in row.items()}
    assert got == want


@pytest.mark.parametrize(("state", "event"), PAIRS, ids=[f"{s.value}-{e.value}" for s, e in PAIRS])
def test_every_pair(state: FlightState, event: Event):
    m = FlightMachine(state)
    want = EXPECTED[state].get(event)
    assert m.can(event) is (want is not None)
    if want is None:
        with pytest.raises(FlightError) as info:
            m.handle(event)
        msg = str(info.value)
        assert repr(event.value) in msg and repr(state.value) in msg
        assert info.value.event == event.value and info.value.state is state
        assert m.state is state  # unchanged
    else:
        tr = m.handle(event.value)  # strings work too
        assert (tr.prev, tr.event, tr.state) == (state, event, want)
        assert m.state is want


def test_unknown_event_is_a_named_error_and_changes_nothing():
    m = FlightMachine(S.STAY)
    with pytest.raises(FlightError, match="'fly' is not allowed in state 'stay'"):
        m.handle("fly")
    assert m.state is S.STAY and not m.can("fly")


def test_error_is_a_falconryd_error_and_lists_legal_events():
    m = FlightMachine(S.ESTOP)
    with pytest.raises(FalconrydError, match=r"allowed: reset"):
        m.handle(E.START)


def test_estop_is_latched_until_reset():
    m = FlightMachine(S.APPROACH)
    m.handle(E.ESTOP)
    for e in Event:
        if e is not E.RESET:
            assert not m.can(e)
    assert m.handle(E.RESET).state is S.IDLE


def test_every_state_is_reachable_from_idle():
    seen, todo = {S.IDLE}, [S.IDLE]
    while todo:
        s = todo.pop()
        for e in legal_events(s):
            n = TRANSITIONS[(s, Event(e))]
            if n not in seen:
                seen.add(n)
                todo.append(n)
    assert seen == set(FlightState)


def test_palm_landing_then_relaunch_or_stop():
    m = FlightMachine()
    for e in (E.START, E.AIRBORNE, E.STRETCH, E.ALIGNED, E.TOUCHDOWN):
        m.handle(e)
    assert m.state is S.LANDED_ON_PALM
    assert not m.can(E.STRETCH) and not m.can(E.BEND)  # gestures don't relaunch
    assert m.handle(E.START).state is S.TAKEOFF


def test_every_state_has_one_row_and_the_sets_follow_from_it() -> None:
    from falconryd.fsm.flight import AIRBORNE_STATES, GROUND_STATES, ROWS
    from falconryd.planner.domains import Mode
    from falconryd.setpoint import ActionKind as A

    assert set(ROWS) == set(FlightState)
    assert {S.TAKEOFF, S.STAY, S.APPROACH, S.FINAL, S.LANDING, S.FAILSAFE} == AIRBORNE_STATES
    assert {S.IDLE, S.LANDED_ON_PALM, S.ESTOP, S.HALTED} == GROUND_STATES
    assert ROWS[S.TAKEOFF].on_entry == (A.ARM, A.TAKEOFF)
    assert ROWS[S.ESTOP].on_entry == (A.EMERGENCY_STOP,)
    assert S.ESTOP in ROWS[S.IDLE].quiet_after  # reset after an e-stop sends nothing
    assert ROWS[S.APPROACH].planner is Mode.APPROACH and ROWS[S.FAILSAFE].planner is None
    # SIGTERM lands from every state that has something to land, and each such event is legal.
    for state, row in ROWS.items():
        if row.on_shutdown is not None:
            assert (state, row.on_shutdown) in TRANSITIONS, state
    assert {s for s, r in ROWS.items() if r.on_shutdown is None} == {
        S.IDLE,
        S.LANDING,
        S.ESTOP,
        S.HALTED,
    }


def test_the_rules_fire_only_legal_events_and_every_guard_is_evaluated() -> None:
    """Each state's tick rules: an event a rule fires is legal in that state, a rule does one
    thing (an event, an act, or — holding — nothing more), every guard is used and the Pilot
    evaluates each one."""
    from falconryd.config import Config
    from falconryd.fsm.flight import ROWS, Guard
    from falconryd.pilot import Pilot

    used = set()
    for state, row in ROWS.items():
        for rule in row.rules:
            used.add(rule.guard)
            assert rule.event is None or rule.act is None, (state, rule)
            if rule.event is not None:
                assert (state, rule.event) in TRANSITIONS, (state, rule)
    assert used == set(Guard)
    assert set(Pilot(Config()).guards) == set(Guard)
    # The flight's own events come from the rules (or the fault path), never from a string.
    fired = {r.event for row in ROWS.values() for r in row.rules if r.event is not None}
    assert fired == {E.AIRBORNE, E.STRETCH, E.BEND, E.ALIGNED, E.TOUCHDOWN, E.MISALIGNED,
                     E.HALT, E.LANDED}  # fmt: skip
    assert not ROWS[S.IDLE].rules and not ROWS[S.LANDED_ON_PALM].rules  # only commands move them
