"""MockRail: homing, soft limits, constant-speed motion on simulated time, stop."""

from __future__ import annotations

import asyncio

import pytest

from clutterscope.drivers import DriverCommandError, DriverTimeoutError
from clutterscope.drivers.mock import MockRail, MockRailConfig


async def test_homing_takes_the_carriage_from_its_start_to_zero_at_homing_speed(clock):
    config = MockRailConfig(initial_position=0.3, homing_speed=0.05)
    async with MockRail(config, clock=clock) as rail:
        assert not rail.homed
        assert rail.position == pytest.approx(0.3)
        start = clock.now()
        await rail.home()
        assert clock.now() - start == pytest.approx(0.3 / 0.05)
        assert rail.homed and rail.position == 0.0


async def test_rail_reports_its_position_during_a_move(clock):
    async with MockRail(clock=clock) as rail:
        await rail.home()
        start = clock.now()
        move = asyncio.create_task(rail.move_to(0.5, 0.1))
        positions = []
        for _ in range(4):
            await clock.sleep(1.0)
            assert rail.moving
            positions.append((clock.now() - start, rail.position))
        await move
        for elapsed, position in positions:
            assert position == pytest.approx(0.1 * elapsed, abs=1e-9)
        assert rail.position == pytest.approx(0.5)
        assert clock.now() - start == pytest.approx(5.0)


async def test_a_move_that_takes_longer_than_its_timeout_stops_the_rail(clock):
    async with MockRail(clock=clock) as rail:
        await rail.home()
        with pytest.raises(DriverTimeoutError):
            await rail.move_to(1.0, 0.01, timeout=2.0)
        assert not rail.moving
        assert rail.position == pytest.approx(0.02, abs=1e-6)


async def test_cancelling_a_move_stops_the_rail_where_it_is(clock):
    async with MockRail(clock=clock) as rail:
        await rail.home()
        move = asyncio.create_task(rail.move_to(1.0, 0.1))
        await clock.sleep(3.0)
        move.cancel()
        with pytest.raises(asyncio.CancelledError):
            await move
        assert not rail.moving
        here = rail.position
        assert here == pytest.approx(0.3, abs=1e-6)
        await clock.sleep(5.0)
        assert rail.position == here


async def test_a_new_move_interrupts_the_running_one(clock):
    async with MockRail(clock=clock) as rail:
        await rail.home()
        first = asyncio.create_task(rail.move_to(1.0, 0.1))
        await clock.sleep(1.0)
        await rail.move_to(0.0, 0.1)
        with pytest.raises(DriverCommandError) as info:
            await first
        assert info.value.code == "interrupted"
        assert rail.position == pytest.approx(0.0)


async def test_wait_for_idle_times_out_while_the_rail_still_moves(clock):
    async with MockRail(clock=clock) as rail:
        await rail.home()
        move = asyncio.create_task(rail.move_to(1.0, 0.1))
        await clock.sleep(0.5)
        with pytest.raises(DriverTimeoutError):
            await rail.wait_for_idle(timeout=1.0)
        await rail.wait_for_idle(timeout=20.0)
        await move
        assert rail.position == pytest.approx(1.0)


async def test_leaving_the_context_during_a_move_stops_the_rail(clock):
    rail = MockRail(clock=clock)
    async with rail:
        await rail.home()
        move = asyncio.create_task(rail.move_to(1.0, 0.1))
        await clock.sleep(1.0)
    with pytest.raises(DriverCommandError):
        await move
    assert not rail.moving


def test_rail_config_refuses_inverted_limits():
    with pytest.raises(ValueError, match="lower_limit"):
        MockRailConfig(lower_limit=1.0, upper_limit=0.0)
