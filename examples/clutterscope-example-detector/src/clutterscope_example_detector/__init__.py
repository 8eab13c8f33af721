"""A spectral-angle anomaly detector, packaged as a clutterscope plugin."""

from .detector import SpectralAngleDetector

__all__ = ["SpectralAngleDetector"]
