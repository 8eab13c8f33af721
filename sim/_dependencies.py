"""The simulation's optional dependencies: pybullet, prosail and earthlib (`clutterscope[sim]`).

Nothing outside this package needs them, so they come with the extra ``sim``. Every import of
one of them is wrapped in `sim_dependency`: without them ``import clutterscope.sim`` raises
`clutterscope.core.MissingDependencyError` naming all that are missing and
``pip install 'clutterscope[sim]'``, not a bare ModuleNotFoundError for the first.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from clutterscope.core import optional_dependency, require_installed

__all__ = ["SIM_EXTRA", "SIM_MODULES", "sim_dependency"]

#: The extra of the distribution that installs the simulation's dependencies.
SIM_EXTRA = "sim"
#: The top-level modules the extra provides (earthlib is read on first use, but checked here).
SIM_MODULES = ("pybullet", "prosail", "earthlib")
_FEATURE = "the simulated cell"


@contextmanager
def sim_dependency(module: str) -> Iterator[None]:
    """Around an import of `module`, one of `SIM_MODULES`.

    Checks first, without importing anything, that every one of `SIM_MODULES` is installed,
    then turns an ImportError inside the block (the module installed but broken, or one of its
    own dependencies missing) into `MissingDependencyError` too.

    Raises:
        MissingDependencyError: As described; the message says ``pip install 'clutterscope[sim]'``.
    """
    require_installed(SIM_MODULES, extra=SIM_EXTRA, feature=_FEATURE)
    with optional_dependency(module, extra=SIM_EXTRA, feature=_FEATURE):
        yield
