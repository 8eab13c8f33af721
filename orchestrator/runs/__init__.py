"""Run folders: the run store and the per-cycle HTML report.

The store writes run.json and the ENVI line files; the report draws a run's results.
"""

from ._report import (
    write_report,
)
from ._store import (
    EnviLineWriter,
    RecoveredRun,
    RunRecord,
    RunStore,
    RunStoreError,
    RunSummary,
    WriterOverflowError,
    jsonable,
    list_runs,
    recover_run,
    write_json_atomic,
)

__all__ = [
    "EnviLineWriter",
    "RunRecord",
    "RunStore",
    "RecoveredRun",
    "RunStoreError",
    "RunSummary",
    "WriterOverflowError",
    "jsonable",
    "list_runs",
    "recover_run",
    "write_json_atomic",
    "write_report",
]
