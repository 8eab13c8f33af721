"""The cycle state machine: the states, one transition table, and the machine that keeps it.

```
          start                        (each stage's state, in order)
  IDLE ─────────> PREPARING ─> SCANNING ─> REGISTERING ─> DETECTING ─> PLANNING
   ^                                                                      │
   │   REPORTING <─ RESCANNING <─ PUSHING <───────────────────────────────┘
   │      │
   └──────┘ done; stop and abort also end in IDLE (the run says stopped / failed)

  any working state ──pause──> PAUSED ──resume──> the state it paused in
  any working state ──fault──> FAULTED ──reset──> IDLE
  any state ──────────estop──> ESTOPPED ──reset──> IDLE      (latched until reset)
```

Verbs (`start`, `pause`, `resume`, `stop`, `abort`, `estop`, `reset`) are the daemon's;
this module only knows which moves are legal. An illegal one raises `TransitionError`.

`STAGE_TABLE` is the one list of the cycle's stages: each `StageRecord` names the stage, the
state it runs in, its coroutine in `clutterscope.orchestrator.cycle._stages` and the run folder it
writes. Everything else that lists stages derives from it: `STAGE_NAMES`, `STAGE_STATES`,
the working states and their order in the transition table here, `_stages.STAGES` and
`_stages.STAGE_FUNCTIONS`, the runner's order in `_cycle` and `_report.STAGES`. It lives here,
the lowest module that needs it: this module imports nothing else of the cycle, so the
stages, the runner and the report can all import it without a cycle. The coroutine is named
rather than held for the same reason (`_stages` imports this module); `_stages` checks at
import that every named coroutine exists.
"""

from __future__ import annotations

import enum
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from ._errors import TransitionError

__all__ = [
    "STAGE_NAMES",
    "STAGE_STATES",
    "STAGE_TABLE",
    "TRANSITIONS",
    "WORKING_STATES",
    "CycleState",
    "StageRecord",
    "StateMachine",
    "Transition",
]

logger = logging.getLogger("clutterscope.orchestrator.transitions")


class CycleState(enum.StrEnum):
    """The states of the cycle state machine (docs/architecture.md, "The cycle state machine")."""

    IDLE = "IDLE"
    PREPARING = "PREPARING"
    SCANNING = "SCANNING"
    REGISTERING = "REGISTERING"
    DETECTING = "DETECTING"
    PLANNING = "PLANNING"
    PUSHING = "PUSHING"
    RESCANNING = "RESCANNING"
    REPORTING = "REPORTING"
    PAUSED = "PAUSED"
    FAULTED = "FAULTED"
    ESTOPPED = "ESTOPPED"


S = CycleState


@dataclass(frozen=True)
class StageRecord:
    """One stage of the cycle.

    Attributes:
        name: The stage's name (run.json's ``stages.<name>``, the ``cycle.<name>.*`` events).
        state: The state of the machine while it runs; each stage has its own.
        coroutine: The name of its ``async def NAME(ctx) -> dict`` in `_stages`.
        folder: The run folder it writes (``runs/<run-id>/<folder>/``), or None when it
            writes none of its own.
    """

    name: str
    state: CycleState
    coroutine: str
    folder: str | None


STAGE_TABLE: tuple[StageRecord, ...] = (
    StageRecord("prepare", S.PREPARING, "prepare", None),  # its references go into scan/
    StageRecord("scan", S.SCANNING, "scan", "scan"),
    StageRecord("register", S.REGISTERING, "register", "scene"),
    StageRecord("detect", S.DETECTING, "detect", "detect"),
    StageRecord("plan", S.PLANNING, "plan", "plan"),
    StageRecord("push", S.PUSHING, "push", "push"),
    StageRecord("rescan", S.RESCANNING, "rescan", "rescan"),
    StageRecord("report", S.REPORTING, "report", "report"),  # and report.html beside it
)
"""The stages of one cycle, in the order they run."""

STAGE_NAMES: tuple[str, ...] = tuple(stage.name for stage in STAGE_TABLE)
"""The stages' names, in order."""

STAGE_STATES: dict[str, CycleState] = {stage.name: stage.state for stage in STAGE_TABLE}
"""The state each cycle stage runs in."""

if len(set(STAGE_NAMES)) != len(STAGE_TABLE) or len(set(STAGE_STATES.values())) != len(
    STAGE_TABLE
):  # pragma: no cover - a table edited wrongly
    raise RuntimeError("STAGE_TABLE: every stage needs a name and a state of its own")

WORKING_STATES: frozenset[CycleState] = frozenset(STAGE_STATES.values())
"""States in which a cycle is running."""

_ORDER = list(STAGE_STATES.values())
# Every working state may pause, fault, be stopped or aborted (to IDLE) and be e-stopped.
_INTERRUPTS = {S.PAUSED, S.FAULTED, S.IDLE, S.ESTOPPED}

TRANSITIONS: dict[CycleState, frozenset[CycleState]] = {
    S.IDLE: frozenset({S.PREPARING, S.ESTOPPED}),
    **{
        state: frozenset(({_ORDER[i + 1]} if i + 1 < len(_ORDER) else set()) | _INTERRUPTS)
        for i, state in enumerate(_ORDER)
    },
    # Resume goes back to the working state the cycle paused in (checked by the machine).
    S.PAUSED: frozenset(WORKING_STATES | {S.IDLE, S.FAULTED, S.ESTOPPED}),
    S.FAULTED: frozenset({S.IDLE, S.ESTOPPED}),
    S.ESTOPPED: frozenset({S.IDLE}),
}
"""The one transition table: state -> the states it may move to."""


@dataclass(frozen=True)
class Transition:
    """One state change.

    Attributes:
        old: The state left.
        new: The state entered.
        reason: Why (a verb, a stage finishing, a fault's cause).
        time: Wall-clock time, s since the epoch.
    """

    old: CycleState
    new: CycleState
    reason: str
    time: float


Listener = Callable[[Transition], None]


class StateMachine:
    """Keeps the current state and allows only the table's transitions.

    Args:
        listeners: Called with every transition, in order (log, publish, run record). A
            listener that raises is logged and skipped: observers never block a transition.
    """

    def __init__(self, listeners: list[Listener] | None = None) -> None:
        self._state = CycleState.IDLE
        self._paused_from: CycleState | None = None
        self.listeners: list[Listener] = list(listeners or [])

    def __repr__(self) -> str:
        return f"StateMachine({self._state.value})"

    @property
    def state(self) -> CycleState:
        """The current state."""
        return self._state

    @property
    def paused_from(self) -> CycleState | None:
        """The working state a pause interrupted, while PAUSED."""
        return self._paused_from

    def can(self, new: CycleState) -> bool:
        """Whether moving to `new` is legal now."""
        if new not in TRANSITIONS[self._state]:
            return False
        if self._state is S.PAUSED and new in WORKING_STATES:
            return new is self._paused_from
        return True

    def transition(self, new: CycleState, reason: str) -> Transition:
        """Move to `new`.

        Raises:
            TransitionError: If the table does not allow it (resuming into another stage
                than the paused one included).
        """
        old = self._state
        if not self.can(new):
            allowed = ", ".join(sorted(s.value for s in TRANSITIONS[old]))
            raise TransitionError(
                f"{old.value} -> {new.value} is not allowed (from {old.value}: {allowed})"
            )
        self._paused_from = old if new is S.PAUSED else None
        self._state = new
        change = Transition(old, new, reason, time.time())
        logger.info("%s -> %s (%s)", old.value, new.value, reason)
        for listener in self.listeners:
            try:
                listener(change)
            except Exception:  # an observer must not affect the machine
                logger.exception("transition listener %r failed", listener)
        return change
