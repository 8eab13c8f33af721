"""clutterscope.orchestrator: the daemon, its client, its configuration and its run store.

The public names are loaded when first used (PEP 562), so `import clutterscope.orchestrator`
costs nothing: the light client commands import this package on the way to the CLI and must
not pay for the daemon's stages (torch, OpenCV, pybullet) they never run.

    from clutterscope.orchestrator import DaemonClient, load_config, serving_daemon
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ._client import DaemonClient
    from ._config import DaemonConfig, default_config, load_config, zenoh_config
    from ._daemon import Daemon, serving_daemon
    from ._errors import BusError, UserError
    from ._evaluate import CycleOutcome, ScenarioSummary, evaluate_scenarios, summarise
    from ._runstore import RunRecord, RunStore, RunStoreError, RunSummary, list_runs
    from ._settings import CycleSettings
    from ._status import CycleEnd, RunStatus

__all__ = [
    "BusError",
    "CycleEnd",
    "CycleOutcome",
    "CycleSettings",
    "Daemon",
    "DaemonClient",
    "DaemonConfig",
    "RunRecord",
    "RunStatus",
    "RunStore",
    "RunStoreError",
    "RunSummary",
    "ScenarioSummary",
    "UserError",
    "default_config",
    "evaluate_scenarios",
    "list_runs",
    "load_config",
    "serving_daemon",
    "summarise",
    "zenoh_config",
]

_HOME = {
    "DaemonClient": "_client",
    "DaemonConfig": "_config",
    "default_config": "_config",
    "load_config": "_config",
    "zenoh_config": "_config",
    "Daemon": "_daemon",
    "serving_daemon": "_daemon",
    "BusError": "_errors",
    "UserError": "_errors",
    "CycleOutcome": "_evaluate",
    "ScenarioSummary": "_evaluate",
    "evaluate_scenarios": "_evaluate",
    "summarise": "_evaluate",
    "RunRecord": "_runstore",
    "RunStore": "_runstore",
    "RunStoreError": "_runstore",
    "RunSummary": "_runstore",
    "list_runs": "_runstore",
    "CycleSettings": "_settings",
    "CycleEnd": "_status",
    "RunStatus": "_status",
}


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
