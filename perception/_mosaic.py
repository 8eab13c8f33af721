"""The paper's registration (section 4.3): homography mosaic of the passes, then onto the ToF.

Passes are joined from the centre pass outward: each new pass is matched (SIFT, exact nearest
neighbours, ratio test) to the mosaic so far, its RANSAC homography maps it onto the canvas, and the
canvas grows by the translation ``t`` that keeps every warped pass in bounds
(``H' = t H``, applied to every pass already placed). The mosaic is then matched to the
Gaussian-blurred ToF image, which the paper found to match the lower-resolution
hyperspectral image better.

One step beyond the paper: the mosaic is resampled to the ToF camera's pixel pitch (known
from the nominal geometry) before it is matched to the ToF image, because SIFT is invariant
to scale but not to the 1.5 : 1 anisotropy of pushbroom pixels (0.6 mm along the track,
0.4 mm across it); the resampling is folded into the homographies.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from ._features import HomographyFit, fit_homography, sift_matches

__all__ = ["Mosaic", "build_mosaic", "centre_out_order", "register_mosaic"]

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Mosaic:
    """Passes joined on one canvas.

    Attributes:
        canvas: (h, w) uint8 mosaic image.
        coverage: (h, w) bool canvas pixels some pass covers.
        transforms: Per pass, its (3, 3) pass -> canvas homography, or None if it could not
            be matched to the mosaic.
        fits: Per pass, the homography fit to the mosaic (None for the centre pass).
        order: The order the passes were joined in.
    """

    canvas: npt.NDArray[np.uint8]
    coverage: npt.NDArray[np.bool_]
    transforms: list[FloatArray | None]
    fits: list[HomographyFit | None]
    order: list[int]


def centre_out_order(n: int) -> list[int]:
    """Pass order from the centre outward: for 5 passes, 2, 1, 3, 0, 4."""
    centre = (n - 1) // 2
    order = [centre]
    for step in range(1, n):
        for k in (centre - step, centre + step):
            if 0 <= k < n:
                order.append(k)
    return order


def _corners(width: int, height: int) -> npt.NDArray[np.float32]:
    return np.array([[[0, 0]], [[width, 0]], [[width, height]], [[0, height]]], np.float32)


def build_mosaic(
    images: list[npt.NDArray[np.uint8]],
    *,
    n_features: int = 1000,
    min_inliers: int = 12,
    contrast_threshold: float = 0.01,
) -> Mosaic:
    """Join pass images from the centre pass outward onto one canvas.

    Args:
        images: Per pass, its enhanced grey image (lines, samples).
        n_features: SIFT keypoints per image.
        min_inliers: Fewest RANSAC inliers to accept a pass.
        contrast_threshold: SIFT contrast threshold (low: hyperspectral bands are soft).

    Returns:
        The mosaic; passes that could not be matched have a None transform.
    """
    order = centre_out_order(len(images))
    centre = order[0]
    transforms: list[FloatArray | None] = [None] * len(images)
    fits: list[HomographyFit | None] = [None] * len(images)
    canvas = images[centre].copy()
    coverage = np.ones(canvas.shape, dtype=bool)
    transforms[centre] = np.eye(3)
    for k in order[1:]:
        image = images[k]
        matches = sift_matches(
            image,
            canvas,
            n_features=n_features,
            dst_mask=coverage.astype(np.uint8),
            contrast_threshold=contrast_threshold,
        )
        fit = fit_homography(matches, min_inliers=min_inliers)
        fits[k] = fit
        if fit.H is None:
            logger.warning("pass %d: %d inliers, not joined to the mosaic", k, fit.n_inliers)
            continue
        h, w = image.shape
        warped = cv2.perspectiveTransform(_corners(w, h), fit.H).reshape(-1, 2)
        ch, cw = canvas.shape
        pts = np.vstack([warped, [[0, 0], [cw, ch]]])
        lo = np.floor(pts.min(axis=0))
        hi = np.ceil(pts.max(axis=0))
        t = np.array([[1.0, 0.0, -lo[0]], [0.0, 1.0, -lo[1]], [0.0, 0.0, 1.0]])
        size = (int(hi[0] - lo[0]), int(hi[1] - lo[1]))
        # H' = t H: every pass placed so far moves with the grown canvas.
        for j, m in enumerate(transforms):
            if m is not None:
                transforms[j] = t @ m
        placed = t @ fit.H
        transforms[k] = placed
        canvas = np.asarray(cv2.warpPerspective(canvas, t, size), dtype=np.uint8)
        coverage = cv2.warpPerspective(coverage.astype(np.uint8), t, size) > 0
        new = cv2.warpPerspective(image, placed, size)
        new_cover = cv2.warpPerspective(np.ones(image.shape, np.uint8), placed, size) > 0
        fresh = new_cover & ~coverage
        canvas[fresh] = new[fresh]
        coverage |= new_cover
    return Mosaic(canvas, coverage, transforms, fits, order)


def register_mosaic(
    mosaic: Mosaic,
    tof_grey: npt.NDArray[np.uint8],
    scale: tuple[float, float],
    *,
    n_features: int = 1000,
    min_inliers: int = 12,
    contrast_threshold: float = 0.01,
) -> tuple[FloatArray | None, HomographyFit]:
    """The canvas -> ToF homography of a mosaic.

    Args:
        mosaic: The mosaic.
        tof_grey: Enhanced, blurred grey ToF image.
        scale: (x, y) resampling of the canvas to the ToF pixel pitch.
        n_features: SIFT keypoints per image.
        min_inliers: Fewest RANSAC inliers to accept.
        contrast_threshold: SIFT contrast threshold.

    Returns:
        ``(canvas -> ToF homography or None, the fit)``.
    """
    # cv2.resize maps pixel centres: x' = s (x + 0.5) - 0.5.
    s = np.array(
        [[scale[0], 0.0, 0.5 * scale[0] - 0.5], [0.0, scale[1], 0.5 * scale[1] - 0.5], [0, 0, 1]]
    )
    h, w = mosaic.canvas.shape
    size = (max(1, round(w * scale[0])), max(1, round(h * scale[1])))
    small = np.asarray(cv2.resize(mosaic.canvas, size, interpolation=cv2.INTER_AREA), np.uint8)
    cover = np.asarray(
        cv2.resize(mosaic.coverage.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST),
        np.uint8,
    )
    matches = sift_matches(
        small,
        tof_grey,
        n_features=n_features,
        src_mask=cover,
        contrast_threshold=contrast_threshold,
    )
    fit = fit_homography(matches, min_inliers=min_inliers)
    if fit.H is None:
        return None, fit
    return fit.H @ s, fit
