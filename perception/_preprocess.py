"""Band-RGB images of passes and the paper's image cleaning (section 4.2).

The pass image used for features is the RGB of the bands nearest 707.48, 537.04 and
477.27 nm (the paper's red, green and blue peaks), averaged to grey, then: non-local-means
denoising (Buades et al.), unsharp masking (Eq. 2) and CLAHE, all with OpenCV.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from ._calibration import Calibration
from ._scanio import EnviRaw

__all__ = [
    "RGB_WAVELENGTHS_NM",
    "Enhancement",
    "band_rgb",
    "enhance",
    "rgb_band_indices",
    "to_grey",
    "to_uint8",
]

#: Red, green and blue band centres of the paper's section 4.2, nm.
RGB_WAVELENGTHS_NM = (707.48, 537.04, 477.27)

UInt8Image = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class Enhancement:
    """Parameters of the cleaning chain.

    Attributes:
        nlm_h: Non-local-means filter strength (grey levels); 0 skips the step.
        nlm_search: Non-local-means search window, px (odd; OpenCV suggests 21, 11 is 3.5x
            faster and matched as well here).
        sharpen_sigma: Gaussian sigma of Eq. 2's blur, px.
        kappa: Eq. 2's proportion of the high-pass added back.
        clahe_clip: CLAHE clip limit; 0 skips the step.
        clahe_tiles: CLAHE tile grid (columns, rows).
    """

    nlm_h: float = 5.0
    nlm_search: int = 11
    sharpen_sigma: float = 2.0
    kappa: float = 1.0
    clahe_clip: float = 2.0
    clahe_tiles: tuple[int, int] = (8, 8)


def rgb_band_indices(wavelengths: npt.ArrayLike) -> list[int]:
    """Indices of the bands nearest 707.48, 537.04 and 477.27 nm, in R, G, B order."""
    wl = np.asarray(wavelengths, dtype=np.float64)
    return [int(np.argmin(np.abs(wl - target))) for target in RGB_WAVELENGTHS_NM]


def band_rgb(
    raw: EnviRaw, calibration: Calibration, wavelengths: npt.ArrayLike
) -> npt.NDArray[np.float32]:
    """(lines, samples, 3) float32 reflectance RGB of a pass (only three bands are read)."""
    idx = rgb_band_indices(wavelengths)
    counts = raw.bands_of_all_lines(idx)
    counts -= calibration.dark[None, :, idx]
    counts *= calibration.gain[None, :, idx]
    return counts


def to_grey(rgb: npt.NDArray[np.floating] | UInt8Image) -> npt.NDArray[np.float32]:
    """Grey by averaging the channels (the paper's conversion), float32."""
    grey: npt.NDArray[np.float32] = np.asarray(rgb, dtype=np.float32).mean(axis=2)
    return grey


def to_uint8(
    image: npt.NDArray[np.floating], mask: npt.NDArray[np.bool_] | None = None
) -> UInt8Image:
    """Stretch an image to 0..255 between its 0.5th and 99.5th percentiles (inside ``mask``)."""
    values = image[mask] if mask is not None else image[np.isfinite(image)]
    if values.size == 0:
        return np.zeros(image.shape, dtype=np.uint8)
    lo, hi = np.percentile(values, (0.5, 99.5))
    scale = 255.0 / max(float(hi - lo), 1e-6)
    out = np.clip((np.nan_to_num(image, nan=float(lo)) - lo) * scale, 0.0, 255.0)
    return np.asarray(np.round(out), dtype=np.uint8)


def enhance(image: UInt8Image, params: Enhancement = Enhancement()) -> UInt8Image:
    """Denoise (non-local means), sharpen (Eq. 2) and equalise (CLAHE) a grey uint8 image.

    Eq. 2: ``sharp = img + kappa * (img - G * img)``, done by ``cv2.addWeighted`` in one step.

    Args:
        image: (H, W) uint8.
        params: The chain's parameters.

    Returns:
        (H, W) uint8.
    """
    if image.dtype != np.uint8 or image.ndim != 2:
        raise ValueError(f"enhance takes a 2-D uint8 image, got {image.dtype} {image.shape}")
    out: UInt8Image = np.ascontiguousarray(image)
    if params.nlm_h > 0:
        denoised = cv2.fastNlMeansDenoising(
            out, None, h=params.nlm_h, templateWindowSize=7, searchWindowSize=params.nlm_search
        )
        out = np.asarray(denoised, dtype=np.uint8)
    if params.kappa > 0:
        blurred = cv2.GaussianBlur(out, (0, 0), params.sharpen_sigma)
        sharp = cv2.addWeighted(out, 1.0 + params.kappa, blurred, -params.kappa, 0.0)
        out = np.asarray(sharp, dtype=np.uint8)
    if params.clahe_clip > 0:
        clahe = cv2.createCLAHE(clipLimit=params.clahe_clip, tileGridSize=params.clahe_tiles)
        out = np.asarray(clahe.apply(out), dtype=np.uint8)
    return np.asarray(out, dtype=np.uint8)
