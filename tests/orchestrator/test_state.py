"""The transition table and the state machine: every state x target pair."""

from __future__ import annotations

import itertools

import pytest

from clutterscope.orchestrator.common import TransitionError
from clutterscope.orchestrator.common._state import (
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


def test_one_stage_table_gives_every_list_of_stages():
    from clutterscope.orchestrator.common import STAGE_NAMES, STAGE_TABLE
    from clutterscope.orchestrator.cycle import _stages
    from clutterscope.orchestrator.runs import _report

    assert _stages.STAGES == STAGE_NAMES == tuple(STAGE_STATES)
    assert list(_stages.STAGE_FUNCTIONS) == list(STAGE_NAMES)
    assert all(
        _stages.STAGE_FUNCTIONS[s.name] is getattr(_stages, s.coroutine) for s in STAGE_TABLE
    )
    assert ORDER == [s.state for s in STAGE_TABLE] and set(ORDER) == WORKING_STATES
    # The report judges every stage but itself from the files, in the table's order.
    assert [name for name, _, _ in _report.STAGES] == [n for n in STAGE_NAMES if n != "report"]
    folders = {s.name: s.folder for s in STAGE_TABLE}
    assert all(folder in (None, folders[name]) for name, folder, _ in _report.STAGES)


def test_run_statuses_and_cycle_ends_are_strings():
    import json

    from clutterscope.orchestrator.common import (
        CYCLE_END_EVENTS,
        FINAL_STATUSES,
        CycleEnd,
        RunStatus,
    )

    assert RunStatus.SUCCEEDED == "succeeded" and json.dumps([RunStatus.FAILED]) == '["failed"]'
    assert FINAL_STATUSES == {"succeeded", "failed", "stopped", "interrupted"}
    assert CYCLE_END_EVENTS == {"cycle.succeeded", "cycle.failed", "cycle.stopped"}
    assert "cycle.stopped" in CYCLE_END_EVENTS
    assert CycleEnd.of(RunStatus.STOPPED) is CycleEnd.STOPPED
    assert CycleEnd.FAILED.status is RunStatus.FAILED
    with pytest.raises(ValueError):
        CycleEnd.of(RunStatus.INTERRUPTED)
