"""The base of clutterscope's error hierarchy, and the error of a malformed file on disk.

```
Exception
└── ClutterscopeError            anything clutterscope raises on purpose
    └── FormatError              a file of a scan or scene folder is missing, unreadable or
                                 inconsistent (also a ValueError); `path` names the file
```

Each package's own base error derives from `ClutterscopeError` (`DriverError`,
`PerceptionError`, `SceneError`, `PluginError`, `UserError`...), so a caller can catch
everything clutterscope reports with one clause and still tell a bug (any other exception)
apart.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ClutterscopeError", "FormatError"]


class ClutterscopeError(Exception):
    """Base of every error clutterscope raises on purpose."""


class FormatError(ClutterscopeError, ValueError):
    """A file of a scan or scene folder is missing, unreadable or inconsistent.

    Args:
        path: The offending file.
        message: What is wrong with it.

    Attributes:
        path: The offending file.
        reason: What is wrong with it.
    """

    def __init__(self, path: str | os.PathLike[str], message: str) -> None:
        self.path = Path(path)
        self.reason = message
        super().__init__(f"{self.path}: {message}")
