"""Names a package exports but imports only when first used (PEP 562)."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, namespace: dict[str, Any], homes: Mapping[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """A package's ``__getattr__`` and ``__dir__`` for names that load on first use.

    Used where importing a package must stay cheap: the light client imports
    `clutterscope.orchestrator` and its `bus` room on the way to `DaemonClient`, and must not
    pay for the daemon, the stages or the driver layer.

    Args:
        package: The package's ``__name__``.
        namespace: Its ``globals()``; a loaded name is cached there, so later look-ups skip
            ``__getattr__``.
        homes: Each exported name and the submodule (relative to `package`) defining it.
    """

    def getattr_(name: str) -> Any:
        home = homes.get(name)
        if home is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{home}"), name)
        namespace[name] = value
        return value

    def dir_() -> list[str]:
        return sorted(homes)

    return getattr_, dir_
