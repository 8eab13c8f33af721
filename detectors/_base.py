"""The detector contract and a small base class that implements its bookkeeping.

A detector follows scikit-learn's estimator habits: hyperparameters are stored verbatim by
`__init__`, `fit(scene)` learns state into attributes ending in `_` and returns `self`, and
`score(scene)` returns an (H, W) float32 anomaly map, higher meaning more anomalous and NaN
outside `scene.valid`. Plugins need not subclass `BaseDetector`; they only need the protocol.
"""

from __future__ import annotations

import inspect
from typing import Any, ClassVar, Protocol, Self, runtime_checkable

import numpy as np
import numpy.typing as npt

from clutterscope.core import Scene

__all__ = ["BaseDetector", "Detector", "NotFittedError", "detector_parameters"]


class NotFittedError(ValueError, AttributeError):
    """`score` was called before `fit` (the same double base as scikit-learn's)."""


@runtime_checkable
class Detector(Protocol):
    """What the orchestrator and the CLI require of a detector class's instances."""

    name: ClassVar[str]

    def fit(self, scene: Scene) -> Self:
        """Learn whatever the detector needs from `scene`; return self."""
        ...

    def score(self, scene: Scene) -> npt.NDArray[np.float32]:
        """Return an (H, W) float32 anomaly map, NaN outside `scene.valid`."""
        ...


def detector_parameters(detector_class: type) -> dict[str, Any] | None:
    """The keyword parameters a detector class accepts, with their defaults.

    Returns:
        A mapping of parameter name to default (`inspect.Parameter.empty` when required), or
        None when `__init__` takes `**kwargs` and so accepts any name.
    """
    signature = inspect.signature(detector_class)
    params: dict[str, Any] = {}
    for name, parameter in signature.parameters.items():
        if parameter.kind is inspect.Parameter.VAR_KEYWORD:
            return None
        if parameter.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY):
            params[name] = parameter.default
    return params


class BaseDetector:
    """Parameter bookkeeping shared by the built-in detectors.

    Subclasses declare their hyperparameters as keyword-only `__init__` arguments and store
    them unchanged on `self`; `get_params` reads them back by introspection, as scikit-learn's
    `BaseEstimator` does.
    """

    name: ClassVar[str] = ""

    def get_params(self) -> dict[str, Any]:
        """The detector's hyperparameters, as passed to `__init__`."""
        names = detector_parameters(type(self)) or {}
        return {key: getattr(self, key) for key in names}

    def _check_fitted(self, *attributes: str) -> None:
        missing = [a for a in attributes if not hasattr(self, a)]
        if missing:
            raise NotFittedError(
                f"{type(self).__name__} is not fitted yet: call fit(scene) before score(scene)"
            )

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({params})"
