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


async def test_a_hold_keeps_virtual_time_still_until_it_is_released():
    clock = SimClock(0.0)
    sleeper = asyncio.create_task(clock.sleep(1.0))
    clock.hold()
    clock.hold()  # holds nest
    # The loop goes idle, as it does while a render runs in a worker thread.
    await asyncio.sleep(0.01)
    clock.release()
    await asyncio.sleep(0.01)
    assert clock.now() == 0.0 and not sleeper.done()
    clock.release()
    await sleeper
    assert clock.now() == 1.0


def test_release_without_a_hold_raises():
    with pytest.raises(RuntimeError, match="without a matching hold"):
        SimClock(0.0).release()


async def test_wait_for_sees_a_condition_at_the_simulated_instant_it_comes_true():
    clock = SimClock(0.0)
    flag: list[float] = []

    async def set_it() -> None:
        await clock.sleep(1.0)
        flag.append(clock.now())

    async def another_device() -> None:
        await clock.sleep(5.0)

    async with asyncio.TaskGroup() as tasks:
        tasks.create_task(set_it())
        tasks.create_task(another_device())
        assert await clock.wait_for(lambda: bool(flag), 10.0, poll=0.5)
        # Not at the next sleeper's deadline (5 s), nor at a poll instant.
        assert clock.now() == 1.0


async def test_wait_for_at_scale_zero_times_out_without_moving_time():
    clock = SimClock(0.0, start=3.0)
    assert not await clock.wait_for(lambda: False, 0.05, poll=1.0)
    assert clock.now() == 3.0


async def test_wait_for_at_scale_zero_sees_a_change_no_clock_activity_reports():
    # A readback that another process updates: nothing sleeps on the clock meanwhile.
    clock = SimClock(0.0)
    flag: list[bool] = []
    asyncio.get_running_loop().call_later(0.02, flag.append, True)
    assert await clock.wait_for(lambda: bool(flag), 5.0, poll=1.0)


async def test_wait_for_polls_simulated_time_when_scaled():
    clock = SimClock(1000.0)
    flag: list[bool] = []

    async def set_it() -> None:
        await clock.sleep(1.0)
        flag.append(True)

    async with asyncio.TaskGroup() as tasks:
        tasks.create_task(set_it())
        assert await clock.wait_for(lambda: bool(flag), 100.0, poll=0.1)
    assert not await clock.wait_for(lambda: False, 0.5, poll=0.1)


async def test_wait_for_raises_what_its_condition_raises():
    clock = SimClock(0.0)

    def broken() -> bool:
        raise KeyError("readback")

    with pytest.raises(KeyError):
        await clock.wait_for(broken, 1.0, poll=0.1)
    sleeper = asyncio.create_task(clock.sleep(1.0))
    calls: list[int] = []

    def broken_later() -> bool:
        calls.append(1)
        if len(calls) > 1:
            raise KeyError("readback")
        return False

    with pytest.raises(KeyError):
        await clock.wait_for(broken_later, 1.0, poll=0.1)
    await sleeper


@pytest.mark.parametrize(("wait", "poll"), [(0.0, 1.0), (math.inf, 1.0), (1.0, math.nan)])
async def test_wait_for_refuses_a_bad_timeout_or_poll(wait, poll):
    with pytest.raises(ValueError, match="wait_for needs"):
        await SimClock(0.0).wait_for(lambda: True, wait, poll=poll)


async def test_a_restarted_virtual_clock_keeps_what_a_sleeper_has_left_to_wait():
    clock = SimClock(0.0)
    await clock.sleep(5000.0)
    woke: list[float] = []

    async def sleeper() -> None:
        await clock.sleep(2.0)
        woke.append(clock.now())

    task = asyncio.create_task(sleeper())
    await asyncio.sleep(0)  # the sleeper registers its deadline, t = 5002
    clock.restart()
    assert clock.now() == 0.0
    await task
    assert woke == [2.0]


@pytest.mark.parametrize("quiet_rounds", range(12))
async def test_a_task_woken_by_a_release_sleeps_before_virtual_time_jumps(quiet_rounds):
    # A camera's line render runs with the clock held; the rail's next poll is pending. When
    # the render's result comes back and the hold ends, the camera must get to ask for its
    # next exposure's sleep before time jumps to the rail's deadline, however many loop
    # iterations earlier the rail's sleep started the count.
    clock = SimClock(0.0)
    loop = asyncio.get_running_loop()
    clock.hold()  # the render in progress
    rail = asyncio.create_task(clock.sleep(0.5))
    for _ in range(quiet_rounds):
        await asyncio.sleep(0)
    rendered: asyncio.Future[None] = loop.create_future()

    def finish() -> None:  # one callback hands over the result, then releases (_WorldThread)
        rendered.set_result(None)
        clock.release()

    async def camera() -> float:
        await rendered
        await clock.sleep(0.06)
        return clock.now()

    exposure = asyncio.create_task(camera())
    await asyncio.sleep(0)
    loop.call_soon(finish)
    assert await exposure == 0.06
    await rail
