"""The `mock` backends: every device kind on simulated time, with fault knobs.

`MOCK_DRIVERS` lists the classes for the plugin registry's `clutterscope_drivers()` hook; each
has `kind`, `name = "mock"` and `params_model`, the model of its ``drivers.<kind>.params``
(`MockParams`: the fault knobs, for fault drills from a configuration). The pushbroom and
ToF mocks take renderer callables, so the simulated workcell plugs in without this module
importing it.

`SimulatedCell` wires the five mocks to one simulated workcell of `clutterscope.sim`; it is
imported on first use, so that importing this module for `MOCK_DRIVERS` does not start the
physics engine's import. The cell's transforms it uses, `CellGeometry` and `ScanPose`, are
`clutterscope.core`'s, re-exported here.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from clutterscope.core import CellGeometry, ScanPose

from ._faults import FaultConfig
from ._mock_arm import HOME_JOINTS, MockArm, MockArmConfig, MockArmParams, MotionObserver
from ._mock_base import MockDevice, MockParams
from ._mock_lamp import MockLamp, MockLampConfig, MockLampParams
from ._mock_pushbroom import LineRenderer, MockPushbroom, MockPushbroomConfig, MockPushbroomParams
from ._mock_rail import MockRail, MockRailConfig, MockRailParams
from ._mock_tof import FrameRenderer, MockTof, MockTofConfig, MockTofParams
from ._synthetic import FlatLineRenderer, FlatTofRenderer

if TYPE_CHECKING:
    from ._sim_cell import CellFollower, SimulatedCell

__all__ = [
    "HOME_JOINTS",
    "MOCK_DRIVERS",
    "CellFollower",
    "CellGeometry",
    "FaultConfig",
    "FlatLineRenderer",
    "FlatTofRenderer",
    "FrameRenderer",
    "LineRenderer",
    "MockArm",
    "MockArmConfig",
    "MockArmParams",
    "MockDevice",
    "MockParams",
    "MockLamp",
    "MockLampConfig",
    "MockLampParams",
    "MockPushbroom",
    "MockPushbroomConfig",
    "MockPushbroomParams",
    "MockRail",
    "MockRailConfig",
    "MockRailParams",
    "MockTof",
    "MockTofConfig",
    "MockTofParams",
    "MotionObserver",
    "ScanPose",
    "SimulatedCell",
]

_SIM_CELL_NAMES = frozenset({"CellFollower", "SimulatedCell"})

MOCK_DRIVERS: tuple[type[MockDevice], ...] = (MockLamp, MockRail, MockPushbroom, MockTof, MockArm)
"""The mock driver classes, one per kind, for `clutterscope_drivers()`."""


def __getattr__(name: str) -> object:
    """Import the simulated cell's names on first access (see the module docstring)."""
    if name in _SIM_CELL_NAMES:
        return getattr(importlib.import_module("._sim_cell", __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
