"""The base of clutterscope's error hierarchy, and the error of a malformed file on disk.

```
Exception
└── ClutterscopeError            anything clutterscope raises on purpose
    ├── FormatError              a file of a scan or scene folder is missing, unreadable or
    │                            inconsistent (also a ValueError); `path` names the file
    └── MissingDependencyError   an optional dependency (an extra of the distribution, such as
                                 `clutterscope[sim]`) is not installed (also an ImportError)
```

Each package's own base error derives from `ClutterscopeError` (`DriverError`,
`PerceptionError`, `SceneError`, `PluginError`, `UserError`...), so a caller can catch
everything clutterscope reports with one clause and still tell a bug (any other exception)
apart.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

__all__ = ["ClutterscopeError", "FormatError", "MissingDependencyError"]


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


class MissingDependencyError(ClutterscopeError, ImportError):
    """A feature needs an optional dependency that is not installed, or cannot be imported.

    The message names the modules and the extra that installs them, e.g. ``the kmeans-ae
    detector needs torch, which is not installed: pip install 'clutterscope[ae]'``.

    Args:
        feature: What needs the modules, as the message's subject ("the simulated cell").
        modules: The missing top-level modules (`ImportError.name` is the first).
        extra: The `clutterscope[...]` extra that installs them.
        reason: Why a module that is installed cannot be imported (the ImportError's text);
            None when the modules are simply absent.

    Attributes:
        feature: As given.
        modules: As given, a tuple.
        extra: As given.
    """

    def __init__(
        self, feature: str, modules: Sequence[str], extra: str, *, reason: str | None = None
    ) -> None:
        self.feature = feature
        self.modules = tuple(modules)
        self.extra = extra
        names = " and ".join(filter(None, [", ".join(self.modules[:-1]), self.modules[-1]]))
        if reason is not None:
            problem = f"which cannot be imported ({reason})"
        elif len(self.modules) > 1:
            problem = "which are not installed"
        else:
            problem = "which is not installed"
        super().__init__(
            f"{feature} needs {names}, {problem}: pip install 'clutterscope[{extra}]'",
            name=self.modules[0],
        )
