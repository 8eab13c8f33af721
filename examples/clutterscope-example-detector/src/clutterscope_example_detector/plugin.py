"""The module the `clutterscope` entry point names: it implements the hooks."""

from clutterscope.plugins import hookimpl

from .detector import SpectralAngleDetector


@hookimpl
def clutterscope_detectors() -> list[type]:
    """The detectors this plugin offers."""
    return [SpectralAngleDetector]
