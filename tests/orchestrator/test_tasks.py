"""Owned background tasks: failures heard, nothing left running once the owner closes."""

from __future__ import annotations

import asyncio
import logging

import pytest

from clutterscope.orchestrator.bus import TaskSet


async def test_a_failed_task_is_logged_with_its_name_and_traceback(caplog):
    tasks = TaskSet("test owner")

    async def fail() -> None:
        raise ValueError("boom")

    with caplog.at_level(logging.ERROR, logger="clutterscope.orchestrator.bus._tasks"):
        task = tasks.spawn(fail(), name="failing-task")
        await asyncio.gather(task, return_exceptions=True)
        await asyncio.sleep(0)  # the done callback
    [record] = [r for r in caplog.records if "failing-task" in r.getMessage()]
    assert "test owner" in record.getMessage() and record.exc_info[1].args == ("boom",)
    assert len(tasks) == 0


async def test_a_failure_goes_to_the_owners_handler_and_a_cancel_is_no_failure():
    failures: list[tuple[str, BaseException]] = []
    tasks = TaskSet("owner", on_failure=lambda t, e: failures.append((t.get_name(), e)))

    async def fail() -> None:
        raise KeyError("gone")

    failing = tasks.spawn(fail(), name="f")
    sleeping = tasks.spawn(asyncio.sleep(3600), name="s")
    await asyncio.gather(failing, return_exceptions=True)
    sleeping.cancel()
    await asyncio.gather(sleeping, return_exceptions=True)
    await asyncio.sleep(0)
    assert [(name, type(exc)) for name, exc in failures] == [("f", KeyError)]


async def test_aclose_cancels_what_runs_waits_for_its_end_and_refuses_new_work():
    tasks = TaskSet("owner")
    cleaned = asyncio.Event()

    async def long_job() -> None:
        try:
            await asyncio.sleep(3600)
        finally:
            await asyncio.sleep(0)  # a cancelled job may still await its clean-up
            cleaned.set()

    job = tasks.spawn(long_job(), name="job")
    await asyncio.sleep(0)
    await tasks.aclose()
    assert job.cancelled() and cleaned.is_set() and len(tasks) == 0
    work = asyncio.sleep(0)
    with pytest.raises(RuntimeError, match="owner: closing"):
        tasks.spawn(work)
    assert work.cr_frame is None  # closed, never left un-awaited


async def test_aclose_gives_running_tasks_their_grace_before_cancelling():
    tasks = TaskSet("owner")
    finish = asyncio.Event()
    quick = tasks.spawn(finish.wait(), name="quick")
    slow = tasks.spawn(asyncio.sleep(3600), name="slow")
    asyncio.get_running_loop().call_soon(finish.set)  # ends within the grace
    await tasks.aclose(grace=1.0)  # returns once the slow one is cancelled and ended
    assert quick.result() is True and slow.cancelled()
