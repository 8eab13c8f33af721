"""SimClock: virtual time at scale 0, scaled wall time otherwise, one timeline for all."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from clutterscope.drivers import Clock, SimClock


def test_sim_clock_is_a_clock():
    assert isinstance(SimClock(), Clock)


@pytest.mark.parametrize("scale", [-1.0, math.nan, math.inf])
def test_sim_clock_refuses_a_negative_or_non_finite_time_scale(scale):
    with pytest.raises(ValueError, match="time_scale"):
        SimClock(scale)


async def test_sleeping_at_scale_zero_advances_simulated_time_instantly():
    clock = SimClock(0.0, start=5.0)
    wall = time.perf_counter()
    await clock.sleep(3600.0)
    assert clock.now() == 3605.0
    assert time.perf_counter() - wall < 0.5


async def test_concurrent_sleepers_at_scale_zero_wake_in_deadline_order_on_one_timeline():
    clock = SimClock(0.0)
    woke: list[tuple[str, float]] = []

    async def sleeper(name: str, dt: float, times: int) -> None:
        for _ in range(times):
            await clock.sleep(dt)
            woke.append((name, clock.now()))

    async with asyncio.TaskGroup() as tasks:
        tasks.create_task(sleeper("fast", 0.06, 10))
        tasks.create_task(sleeper("slow", 0.25, 2))
    stamps = [t for _, t in woke]
    assert stamps == sorted(stamps)
    assert [t for name, t in woke if name == "slow"] == pytest.approx([0.25, 0.5])
    assert [t for name, t in woke if name == "fast"][-1] == pytest.approx(0.6)


async def test_a_cancelled_sleep_does_not_move_time_to_its_deadline():
    clock = SimClock(0.0)
    task = asyncio.create_task(clock.sleep(100.0))
    await asyncio.sleep(0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    await clock.sleep(1.0)
    assert clock.now() == pytest.approx(1.0)


async def test_a_time_scale_of_ten_runs_simulated_time_ten_times_faster():
    clock = SimClock(10.0)
    wall = time.perf_counter()
    start = clock.now()
    await clock.sleep(1.0)
    elapsed_wall = time.perf_counter() - wall
    assert clock.now() - start == pytest.approx(10 * elapsed_wall, rel=0.2)
    assert 0.09 <= elapsed_wall < 0.5


async def test_sleep_refuses_a_negative_duration():
    with pytest.raises(ValueError, match="dt"):
        await SimClock(0.0).sleep(-1.0)
