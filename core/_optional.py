"""Optional dependencies: the extras of the distribution, checked where a feature needs them.

`pip install clutterscope` leaves out the heavy packages that only some features use; each
comes with an extra (pyproject.toml): ``sim`` (pybullet, prosail, earthlib: the simulated cell)
and ``ae`` (torch: the kmeans-ae detector's autoencoder). A feature that needs one says so in
one line, a `MissingDependencyError` naming the extra, instead of a bare ModuleNotFoundError:

* `require_installed` checks that modules can be found without importing them (cheap, and no
  side effect such as pybullet's banner), before the work starts;
* `optional_dependency` wraps the imports themselves, for a package that is installed but
  cannot be imported (one of its own dependencies missing, a broken build).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

from ._errors import MissingDependencyError

__all__ = ["is_installed", "optional_dependency", "require_installed"]


def is_installed(module: str) -> bool:
    """Whether the top-level `module` can be found (or is already imported); nothing is imported.

    Args:
        module: A top-level module name, such as ``"torch"``.
    """
    try:
        return importlib.util.find_spec(module) is not None
    except ValueError:  # imported, without a spec (a module object made at run time)
        return True
    except ImportError:  # a finder that refuses the name
        return False


def require_installed(modules: Sequence[str], *, extra: str, feature: str) -> None:
    """Raise `MissingDependencyError` naming every one of `modules` that is not installed.

    Args:
        modules: Top-level module names.
        extra: The extra that installs them (``"sim"``, ``"ae"``).
        feature: What needs them, the message's subject (``"the simulated cell"``).

    Raises:
        MissingDependencyError: If any of `modules` cannot be found.
    """
    missing = [module for module in modules if not is_installed(module)]
    if missing:
        raise MissingDependencyError(feature, missing, extra)


@contextmanager
def optional_dependency(module: str, *, extra: str, feature: str) -> Iterator[None]:
    """Turn an ImportError raised inside the block into a `MissingDependencyError`.

    Args:
        module: The top-level module the block imports (named when it is installed but its
            import fails for another reason).
        extra: The extra that installs it.
        feature: What needs it, the message's subject.

    Raises:
        MissingDependencyError: If the block raises ImportError: the missing module's own name
            for a ModuleNotFoundError (`module` itself, or one of its dependencies), else
            `module` with the ImportError's text.
    """
    try:
        yield
    except MissingDependencyError:
        raise
    except ModuleNotFoundError as exc:
        missing = exc.name.partition(".")[0] if exc.name else module
        raise MissingDependencyError(feature, [missing], extra) from exc
    except ImportError as exc:
        raise MissingDependencyError(feature, [module], extra, reason=str(exc)) from exc
