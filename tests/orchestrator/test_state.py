"""The transition table and the state machine: every state x target pair."""

from __future__ import annotations

import itertools

import pytest

from clutterscope.orchestrator._errors import TransitionError
from clutterscope.orchestrator._state import (
    STAGE_STATES,
    TRANSITIONS,
    WORKING_STATES,
    CycleState,
    StateMachine,
)

S = CycleState
ORDER = list(STAGE_STATES.values())


def machine_in(state: CycleState, paused_from: CycleState = S.SCANNING) -> StateMachine:
    """A machine driven along legal transitions into `state`."""
    m = StateMachine()
    if state is S.IDLE:
        return m
    if state is S.ESTOPPED:
        m.transition(S.ESTOPPED, "estop")
        return m
    target = paused_from if state is S.PAUSED else state
    if target is S.FAULTED:
        target = S.PREPARING
    for s in ORDER[: ORDER.index(target) + 1]:
        m.transition(s, "stage")
    if state is S.PAUSED:
        m.transition(S.PAUSED, "pause")
    if state is S.FAULTED:
        m.transition(S.FAULTED, "fault")
    return m


@pytest.mark.parametrize(
    ("old", "new"), list(itertools.product(CycleState, CycleState)), ids=lambda s: s.value
)
def test_every_pair_follows_the_table(old: CycleState, new: CycleState):
    m = machine_in(old)
    allowed = new in TRANSITIONS[old] and (
        old is not S.PAUSED or new not in WORKING_STATES or new is S.SCANNING
    )
    if allowed:
        change = m.transition(new, "test")
        assert (change.old, change.new, m.state) == (old, new, new)
    else:
        with pytest.raises(TransitionError):
            m.transition(new, "test")
        assert m.state is old


def test_stages_follow_one_another_in_order_and_only_forwards():
    m = StateMachine()
    for state in ORDER:
        m.transition(state, "next")
    m.transition(S.IDLE, "done")
    m = machine_in(S.DETECTING)
    with pytest.raises(TransitionError):
        m.transition(S.SCANNING, "backwards")


def test_resume_returns_only_to_the_paused_stage():
    m = machine_in(S.PAUSED, paused_from=S.PUSHING)
    assert m.paused_from is S.PUSHING
    with pytest.raises(TransitionError):
        m.transition(S.RESCANNING, "skip ahead")
    m.transition(S.PUSHING, "resume")
    assert m.paused_from is None


def test_faulted_and_estopped_leave_only_by_reset_to_idle():
    for latched in (S.FAULTED, S.ESTOPPED):
        m = machine_in(latched)
        for state in ORDER:
            with pytest.raises(TransitionError):
                m.transition(state, "start while latched")
        m.transition(S.IDLE, "reset")


def test_a_failing_listener_does_not_block_a_transition():
    seen = []

    def broken(change):
        raise RuntimeError("observer bug")

    m = StateMachine([broken, seen.append])
    m.transition(S.PREPARING, "start")
    assert m.state is S.PREPARING and seen[0].new is S.PREPARING
