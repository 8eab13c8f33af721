"""One cycle: the stage coroutines and the runner.

The stages are written against the driver Protocols; the runner moves the state machine
through them.
"""

from ._runner import (
    CycleRunner,
    CycleSpec,
    Interlock,
)
from ._stages import (
    CellDrivers,
    CycleContext,
)
from ._truth import (
    SimulatedTruth,
    ToFTruth,
    TruthSource,
)

__all__ = [
    "CellDrivers",
    "CycleContext",
    "CycleRunner",
    "CycleSpec",
    "Interlock",
    "SimulatedTruth",
    "ToFTruth",
    "TruthSource",
]
