"""MockLamp: first-order warm-up on simulated time."""

from __future__ import annotations

import asyncio
import math

import pytest

from clutterscope.drivers import DriverCommandError, DriverTimeoutError
from clutterscope.drivers.mock import MockLamp, MockLampConfig


async def test_warm_fraction_rises_monotonically_after_switch_on(clock):
    async with MockLamp(MockLampConfig(time_constant=20.0), clock=clock) as lamp:
        await lamp.ensure_on()
        fractions = []
        for _ in range(40):
            fractions.append(lamp.state.warm_fraction)
            await clock.sleep(5.0)
        assert all(b > a for a, b in zip(fractions, fractions[1:], strict=False))
        assert 0.0 <= fractions[0] < 0.01 and fractions[-1] > 0.99
        start = fractions[0]
        # First order: 1 - exp(-t / tau) after one time constant (t = 20 s, 4 samples).
        assert fractions[4] == pytest.approx(1 - (1 - start) * math.exp(-1.0), abs=1e-3)


async def test_wait_for_warm_times_out_with_driver_timeout_error_when_the_timeout_is_short(
    clock,
):
    async with MockLamp(MockLampConfig(time_constant=20.0), clock=clock) as lamp:
        await lamp.ensure_on()
        start = clock.now()
        with pytest.raises(DriverTimeoutError) as info:
            await lamp.wait_for_warm(timeout=5.0)
        assert clock.now() - start == pytest.approx(5.0, abs=1e-6)
        assert info.value.device == "mock-lamp"
        assert not lamp.state.warm


async def test_wait_for_warm_returns_when_the_threshold_is_reached(clock):
    config = MockLampConfig(time_constant=20.0, warm_threshold=0.99)
    async with MockLamp(config, clock=clock) as lamp:
        await lamp.ensure_on()
        start = clock.now()
        await lamp.wait_for_warm(timeout=600.0)
        # 1 - exp(-t / 20) = 0.99 at t = 20 ln 100.
        assert clock.now() - start == pytest.approx(20.0 * math.log(100.0), rel=1e-3)
        assert lamp.state.warm


async def test_switching_on_again_keeps_the_warm_up(clock):
    async with MockLamp(clock=clock) as lamp:
        await lamp.ensure_on()
        await clock.sleep(30.0)
        before = lamp.state.warm_fraction
        await lamp.ensure_on()
        assert lamp.state.warm_fraction >= before


async def test_a_lamp_switched_off_cools_and_stops_counting_as_warm(clock):
    async with MockLamp(MockLampConfig(initial_warm_fraction=1.0), clock=clock) as lamp:
        await lamp.ensure_on()
        assert lamp.state.warm
        await lamp.ensure_off()
        await clock.sleep(20.0)
        state = lamp.state
        assert not state.on and not state.warm
        assert 0.3 < state.warm_fraction < 0.4


async def test_switching_off_during_wait_for_warm_raises_command_error(clock):
    async with MockLamp(clock=clock) as lamp:
        await lamp.ensure_on()

        async def switch_off_later() -> None:
            await clock.sleep(2.0)
            await lamp.ensure_off()

        off = asyncio.create_task(switch_off_later())
        with pytest.raises(DriverCommandError) as info:
            await lamp.wait_for_warm(timeout=600.0)
        await off
        assert info.value.code == "lamp_off"


def test_lamp_config_rejects_unknown_keys():
    with pytest.raises(ValueError, match="extra"):
        MockLampConfig(time_constnat=3.0)  # type: ignore[call-arg]
