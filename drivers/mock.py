"""The `mock` backends: every device kind on simulated time, with fault knobs.

`MOCK_DRIVERS` lists the classes for the plugin registry's `clutterscope_drivers()` hook; each
has `kind` and `name = "mock"`. The pushbroom and ToF mocks take renderer callables, so the
simulated workcell plugs in without this module importing it.
"""

from __future__ import annotations

from ._mock_arm import HOME_JOINTS, MockArm, MockArmConfig
from ._mock_base import MockDevice
from ._mock_lamp import MockLamp, MockLampConfig
from ._mock_pushbroom import LineRenderer, MockPushbroom, MockPushbroomConfig
from ._mock_rail import MockRail, MockRailConfig
from ._mock_tof import FrameRenderer, MockTof, MockTofConfig
from ._synthetic import FlatLineRenderer, FlatTofRenderer

__all__ = [
    "HOME_JOINTS",
    "MOCK_DRIVERS",
    "FlatLineRenderer",
    "FlatTofRenderer",
    "FrameRenderer",
    "LineRenderer",
    "MockArm",
    "MockArmConfig",
    "MockDevice",
    "MockLamp",
    "MockLampConfig",
    "MockPushbroom",
    "MockPushbroomConfig",
    "MockRail",
    "MockRailConfig",
    "MockTof",
    "MockTofConfig",
]

MOCK_DRIVERS: tuple[type[MockDevice], ...] = (MockLamp, MockRail, MockPushbroom, MockTof, MockArm)
"""The mock driver classes, one per kind, for `clutterscope_drivers()`."""
