"""Backend lists for the driver conformance suites.

Each `*_BACKENDS` list holds one `pytest.param(factory, id=...)` per implementation of a kind;
the conformance suites run over every entry, so a real backend (behind its replayed captures or
a fake controller) joins by adding its factory here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pytest

from clutterscope.drivers import Arm, Lamp, Pushbroom, Rail, SimClock, Tof
from clutterscope.drivers.mock import (
    MockArm,
    MockLamp,
    MockPushbroom,
    MockRail,
    MockRailConfig,
    MockTof,
)


@dataclass
class PushbroomRig:
    """A pushbroom camera and the rail it rides on (the camera streams only while it moves)."""

    camera: Pushbroom
    rail: Rail


def make_mock_lamp(clock: SimClock) -> Lamp:
    return MockLamp(clock=clock)


def make_mock_rail(clock: SimClock) -> Rail:
    return MockRail(MockRailConfig(max_speed=0.2, homing_speed=0.2), clock=clock)


def make_mock_pushbroom(clock: SimClock) -> PushbroomRig:
    rail = make_mock_rail(clock)
    return PushbroomRig(camera=MockPushbroom(rail=rail, clock=clock), rail=rail)


def make_mock_tof(clock: SimClock) -> Tof:
    return MockTof(clock=clock)


def make_mock_arm(clock: SimClock) -> Arm:
    return MockArm(clock=clock)


LAMP_BACKENDS = [pytest.param(make_mock_lamp, id="mock")]
RAIL_BACKENDS = [pytest.param(make_mock_rail, id="mock")]
PUSHBROOM_BACKENDS = [pytest.param(make_mock_pushbroom, id="mock")]
TOF_BACKENDS = [pytest.param(make_mock_tof, id="mock")]
ARM_BACKENDS = [pytest.param(make_mock_arm, id="mock")]


def _camera_of(factory: Callable[[SimClock], PushbroomRig]) -> Callable[[SimClock], Pushbroom]:
    return lambda clock: factory(clock).camera


# Every device, for the lifecycle suite: id "<kind>-<backend>".
DEVICE_BACKENDS = [
    *(pytest.param(p.values[0], id=f"lamp-{p.id}") for p in LAMP_BACKENDS),
    *(pytest.param(p.values[0], id=f"rail-{p.id}") for p in RAIL_BACKENDS),
    *(pytest.param(_camera_of(p.values[0]), id=f"pushbroom-{p.id}") for p in PUSHBROOM_BACKENDS),
    *(pytest.param(p.values[0], id=f"tof-{p.id}") for p in TOF_BACKENDS),
    *(pytest.param(p.values[0], id=f"arm-{p.id}") for p in ARM_BACKENDS),
]
