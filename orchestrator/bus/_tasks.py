"""Background tasks with an owner.

Every task the orchestrator starts has an owner that holds a strong reference to it (the event
loop keeps only weak ones), hears of its failure and, when the owner closes, cancels it and
waits for it to end. Where a task lives for one block of one coroutine (the daemon's state
heartbeat) the owner is an `asyncio.TaskGroup`; where it lives as long as an object that is
entered and left by separate calls, maybe from separate tasks (a bus's request handlers, a
node's jobs, a proxy's followers), the owner is a `TaskSet`.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Coroutine, Iterator
from typing import Any, TypeVar

__all__ = ["TaskSet"]

logger = logging.getLogger(__name__)

T = TypeVar("T")

_SLOW_CANCEL = 2.0
"""Seconds after which `TaskSet.aclose` warns about tasks that are still ending."""


class TaskSet:
    """The tasks one object started, until each ends.

    A task that fails (ends with an exception other than its cancellation) is reported to
    `on_failure`, or logged with its traceback when there is none; `aclose` refuses new
    tasks, cancels the running ones and returns once every one has ended.

    Args:
        owner: Who owns the tasks, for log messages ("pushbroom proxy").
        on_failure: Called on the loop with a failed task and its exception.
    """

    def __init__(
        self,
        owner: str,
        *,
        on_failure: Callable[[asyncio.Task[Any], BaseException], None] | None = None,
    ) -> None:
        self.owner = owner
        self._on_failure = on_failure
        self._tasks: set[asyncio.Task[Any]] = set()
        self._closed = False

    def __repr__(self) -> str:
        return f"TaskSet({self.owner!r}, running={len(self._tasks)}, closed={self._closed})"

    def __len__(self) -> int:
        return len(self._tasks)

    def __iter__(self) -> Iterator[asyncio.Task[Any]]:
        return iter(set(self._tasks))

    @property
    def closed(self) -> bool:
        """Whether `aclose` has begun (no new tasks are taken)."""
        return self._closed

    def spawn(self, work: Coroutine[Any, Any, T], *, name: str | None = None) -> asyncio.Task[T]:
        """Run `work` as a task of this set.

        Raises:
            RuntimeError: Once the set is closing (`work` is closed, never run).
        """
        if self._closed:
            work.close()
            raise RuntimeError(f"{self.owner}: closing, no new tasks")
        task = asyncio.get_running_loop().create_task(work, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is None:
            return
        if self._on_failure is None:
            logger.error("%s: task %s failed", self.owner, task.get_name(), exc_info=exc)
            return
        try:
            self._on_failure(task, exc)
        except Exception:  # a failing failure handler must not hide the first failure
            logger.exception("%s: handling the failure of %s failed", self.owner, task.get_name())
            logger.error("%s: task %s failed", self.owner, task.get_name(), exc_info=exc)

    async def aclose(self, *, grace: float = 0.0) -> None:
        """Refuse new tasks, end the running ones and wait until each has ended.

        Args:
            grace: Seconds the running tasks get to end by themselves before they are
                cancelled (0: cancel at once).
        """
        self._closed = True
        pending = set(self._tasks)
        if pending and grace > 0:
            _, pending = await asyncio.wait(pending, timeout=grace)
        if not pending:
            return
        for task in pending:
            task.cancel()
        _, late = await asyncio.wait(pending, timeout=_SLOW_CANCEL)
        if late:
            logger.warning(
                "%s: still waiting for %s, cancelled %.0f s ago",
                self.owner,
                ", ".join(sorted(t.get_name() for t in late)),
                _SLOW_CANCEL,
            )
            await asyncio.wait(late)
