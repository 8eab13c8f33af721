"""Errors and warnings of the perception layer, one hierarchy.

```
clutterscope.core.ClutterscopeError
└── PerceptionError              anything perception cannot do with its input
    ├── ScanFormatError          a scan folder file is missing, unreadable or inconsistent
    │                            (also a core FormatError, a ValueError); `path` names the file
    └── RegistrationError        the data are readable but cannot be registered
UserWarning
└── RegistrationWarning          a documented fallback was taken (recorded in the run record)
```
"""

from __future__ import annotations

import os
from pathlib import Path

from clutterscope.core import ClutterscopeError, FormatError

__all__ = ["PerceptionError", "RegistrationError", "RegistrationWarning", "ScanFormatError"]


class PerceptionError(ClutterscopeError):
    """Base of every error raised by perception."""


class ScanFormatError(PerceptionError, FormatError):
    """A file of a scan folder is missing, unreadable or inconsistent with the others.

    As every `FormatError`, it is made from the file's path and a message, and keeps them as
    `path` and `reason`.
    """


class RegistrationError(PerceptionError):
    """The scan is readable but cannot be registered (no pass overlaps the ToF frame...).

    Args:
        message: What went wrong.
        path: The file the failure is about, when there is one.

    Attributes:
        path: The file the failure is about, or None.
    """

    def __init__(self, message: str, path: str | os.PathLike[str] | None = None) -> None:
        self.path = Path(path) if path is not None else None
        super().__init__(f"{self.path}: {message}" if self.path is not None else message)


class RegistrationWarning(UserWarning):
    """Registration took a documented fallback (nominal geometry, a skipped pass...)."""
