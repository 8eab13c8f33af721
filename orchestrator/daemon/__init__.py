"""The long-lived daemon and the processes around it.

A driver's serve process, the embedded simulated cell, and the scenario evaluation that
drives cycles through a daemon.
"""

from ._daemon import (
    Daemon,
    serving_daemon,
)
from ._driver_serve import (
    serve_driver,
)
from ._evaluate import (
    PAPER_TABLE_1,
    PAPER_TABLE_2,
    CycleOutcome,
    ScenarioSummary,
    evaluate_scenarios,
    summarise,
)

__all__ = [
    "CycleOutcome",
    "Daemon",
    "PAPER_TABLE_1",
    "PAPER_TABLE_2",
    "ScenarioSummary",
    "evaluate_scenarios",
    "serve_driver",
    "serving_daemon",
    "summarise",
]
