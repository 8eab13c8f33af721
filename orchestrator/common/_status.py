"""How a run ends: its status in run.json and the event the cycle publishes at its end.

Both are `str`-valued enums, so a member is its string everywhere: in JSON, in a comparison
with ``"succeeded"``, as a dict key or set member next to plain strings. This module imports
nothing else of the orchestrator, so the light client can use it.
"""

from __future__ import annotations

import enum

__all__ = ["CYCLE_END_EVENTS", "FINAL_STATUSES", "CycleEnd", "RunStatus"]


class RunStatus(enum.StrEnum):
    """A run's ``status`` in run.json: running until the cycle ends, then one of the others."""

    RUNNING = "running"
    """The cycle is under way (or its process died; a restarted daemon marks it interrupted)."""
    SUCCEEDED = "succeeded"
    """Every stage completed."""
    FAILED = "failed"
    """A fault, an abort or an emergency stop ended the cycle (the run's cause says which)."""
    STOPPED = "stopped"
    """The operator stopped the cycle at a safe point."""
    INTERRUPTED = "interrupted"
    """The daemon stopped while the cycle ran; found and marked by the next daemon."""

    @property
    def final(self) -> bool:
        """Whether the run has ended with this status."""
        return self is not RunStatus.RUNNING


FINAL_STATUSES: frozenset[RunStatus] = frozenset(s for s in RunStatus if s.final)
"""Statuses `RunStore.finish` accepts."""


class CycleEnd(enum.StrEnum):
    """The event the cycle runner publishes when a cycle ends, named ``cycle.<status>``.

    An interrupted run has none: its daemon was gone before it could publish.
    """

    SUCCEEDED = "cycle.succeeded"
    FAILED = "cycle.failed"
    STOPPED = "cycle.stopped"

    @classmethod
    def of(cls, status: RunStatus) -> CycleEnd:
        """The end event of a cycle whose run ended with `status`.

        Raises:
            ValueError: For a status no cycle publishes (running, interrupted).
        """
        return cls(f"cycle.{RunStatus(status).value}")

    @property
    def status(self) -> RunStatus:
        """The run status this event reports."""
        return RunStatus(self.value.removeprefix("cycle."))


CYCLE_END_EVENTS: frozenset[CycleEnd] = frozenset(CycleEnd)
"""The names of the cycle-end events (members compare equal to the plain names)."""
