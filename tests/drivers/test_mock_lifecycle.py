"""What all mocks share: the registry attributes, safe exit, configs that forbid typos."""

from __future__ import annotations

import asyncio

import pytest

from clutterscope.drivers import DriverConnectError, FaultConfig, Stoppable
from clutterscope.drivers.mock import MOCK_DRIVERS, MockArm, MockArmConfig, MockRail


def test_mock_drivers_list_one_class_per_kind_named_mock():
    assert sorted(cls.kind for cls in MOCK_DRIVERS) == ["arm", "lamp", "pushbroom", "rail", "tof"]
    assert {cls.name for cls in MOCK_DRIVERS} == {"mock"}


async def test_exit_after_a_disconnect_still_closes_the_device_and_keeps_the_blocks_error(clock):
    arm = MockArm(MockArmConfig(faults=FaultConfig(disconnect_on_call=1)), clock=clock)
    with pytest.raises(DriverConnectError):
        async with arm:
            await arm.move_joints(arm.joints, 1.0)
    with pytest.raises(RuntimeError, match="closed"):
        await arm.move_joints(arm.joints, 1.0)


async def test_a_cancelled_block_stops_every_stoppable_device_on_exit(clock):
    rail = MockRail(clock=clock)
    arm = MockArm(clock=clock)

    async def cell() -> None:
        async with rail, arm:
            await rail.home()
            target = arm.joints
            target[0] += 1.0
            async with asyncio.TaskGroup() as tasks:
                tasks.create_task(rail.move_to(1.0, 0.1))
                tasks.create_task(arm.move_joints(target, 0.1))

    task = asyncio.create_task(cell())
    await clock.sleep(2.0)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    assert isinstance(rail, Stoppable) and isinstance(arm, Stoppable)
    assert not rail.moving and not arm.moving
    assert 0.0 < rail.position < 1.0


def test_the_plugin_registry_lists_the_mocks_by_kind_and_name():
    from clutterscope.plugins import hookimpl, load_registry

    class MockDriversPlugin:
        @hookimpl
        def clutterscope_drivers(self) -> list[type]:
            return list(MOCK_DRIVERS)

    registry = load_registry(entry_points=False, extra_plugins=[("mocks", MockDriversPlugin())])
    assert not registry.broken
    for cls in MOCK_DRIVERS:
        assert registry.driver(cls.kind, "mock") is cls
