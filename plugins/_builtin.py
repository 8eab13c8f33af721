"""clutterscope's own plugins, registered through the same hooks as everyone else's."""

from __future__ import annotations

from .hookspecs import hookimpl


@hookimpl
def clutterscope_detectors() -> list[type]:
    """The built-in detectors."""
    from clutterscope.detectors import KMeansAutoencoderDetector, RXDetector

    return [RXDetector, KMeansAutoencoderDetector]


@hookimpl
def clutterscope_planners() -> list[type]:
    """The built-in planners."""
    from clutterscope.planners import RadialPushPlanner

    return [RadialPushPlanner]


@hookimpl
def clutterscope_drivers() -> list[type]:
    """The mock drivers of the simulated cell."""
    from clutterscope.drivers.mock import MOCK_DRIVERS

    return list(MOCK_DRIVERS)
