"""The driver layer's errors, one hierarchy.

```
clutterscope.core.ClutterscopeError
└── DriverError                  any failure of a device or of a command sent to it
    ├── DriverConnectError       cannot connect, or the connection was lost
    ├── DriverCommandError       the device refused or failed a command (limits, reach, state)
    ├── InterlockTripped         a safety interlock stopped the device (protective stop)
    └── DriverTimeoutError       a wait ran out of time (also a built-in TimeoutError)
```

Every error carries `device` (the device's name, e.g. "mock-rail") and `code` (a short
machine-readable reason such as "not_homed" or "unreachable") so that the orchestrator can
report it over the bus without parsing messages.
"""

from __future__ import annotations

from clutterscope.core import ClutterscopeError

__all__ = [
    "DriverCommandError",
    "DriverConnectError",
    "DriverError",
    "DriverTimeoutError",
    "InterlockTripped",
]


class DriverError(ClutterscopeError):
    """Base of every error raised by a driver.

    Args:
        message: What went wrong and, where it helps, what to do about it.
        device: The name of the device that raised it.
        code: A short machine-readable reason (snake_case).

    Attributes:
        device: The name of the device that raised it.
        code: A short machine-readable reason (snake_case).
    """

    def __init__(self, message: str, *, device: str, code: str = "error") -> None:
        super().__init__(message)
        self.device = device
        self.code = code

    def __str__(self) -> str:
        return f"{self.device}: {super().__str__()} [{self.code}]"


class DriverConnectError(DriverError):
    """The device cannot be reached, or the connection to it was lost."""


class DriverCommandError(DriverError):
    """The device refused or failed a command: a limit, an unreachable target, a wrong state."""


class InterlockTripped(DriverError):  # noqa: N818 -- a public name, sent in error replies
    """A safety interlock (protective stop, e-stop, door) stopped the device."""


class DriverTimeoutError(DriverError, TimeoutError):
    """A wait on the device ran out of time; also a `TimeoutError` for generic handlers."""
