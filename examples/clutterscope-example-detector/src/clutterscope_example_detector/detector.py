"""Spectral angle to the scene's typical spectrum: a brightness-invariant anomaly score.

The spectral angle between a pixel x and a reference spectrum r is the angle between the two
vectors, atan2(|x - (x . u) u|, x . u) with u = r / |r|. It ignores how bright a pixel is and
measures only how its spectral shape differs from the reference: shading and the distance to
the lamp change brightness, a foreign material changes shape.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Literal, Self

import numpy as np
import numpy.typing as npt
from clutterscope.detectors import BaseDetector, Scene, SceneError

__all__ = ["SpectralAngleDetector"]

Reference = Literal["mean", "median"]


class SpectralAngleDetector(BaseDetector):
    """Spectral angle (radians) of every valid pixel to the scene's mean or median spectrum.

    Args:
        reference: "mean" or "median" spectrum of the valid pixels. The median resists
            anomalies that cover a large part of the scene.
        chunk_pixels: About how many pixels are processed at once; bounds working memory.
        max_pixels: The median is taken over at most this many valid pixels, drawn at random.
        random_state: Seed for that draw (None: a fresh draw every fit).
    """

    name = "spectral-angle"

    def __init__(
        self,
        *,
        reference: Reference = "mean",
        chunk_pixels: int = 65536,
        max_pixels: int = 100_000,
        random_state: int | None = 0,
    ) -> None:
        self.reference = reference
        self.chunk_pixels = chunk_pixels
        self.max_pixels = max_pixels
        self.random_state = random_state

    def fit(self, scene: Scene) -> Self:
        """Compute the reference spectrum from the valid pixels of `scene`."""
        if self.reference not in ("mean", "median"):
            raise ValueError(f"reference must be 'mean' or 'median', got {self.reference!r}")
        if self.chunk_pixels < 1 or self.max_pixels < 1:
            raise ValueError("chunk_pixels and max_pixels must be positive")
        count = int(scene.valid.sum())
        if count == 0:
            raise SceneError(f"scene {scene.name!r} has no valid pixels")
        if self.reference == "mean":
            total = np.zeros(scene.shape[2])
            for rows in self._row_chunks(scene):
                total += scene.cube[rows][scene.valid[rows]].sum(axis=0, dtype=np.float64)
            spectrum = total / count
        else:
            spectrum = np.median(self._sample(scene, count), axis=0).astype(np.float64)
        norm = float(np.linalg.norm(spectrum))
        if not np.isfinite(norm) or norm == 0.0:
            raise SceneError(
                f"scene {scene.name!r}: the {self.reference} spectrum has no direction"
            )
        self.reference_ = spectrum
        self.n_pixels_ = count
        return self

    def score(self, scene: Scene) -> npt.NDArray[np.float32]:
        """The (H, W) float32 spectral angle in radians, NaN outside `scene.valid`."""
        self._check_fitted("reference_")
        bands = scene.shape[2]
        if bands != self.reference_.shape[0]:
            raise SceneError(f"fitted on {self.reference_.shape[0]} bands, scene has {bands}")
        unit = self.reference_ / np.linalg.norm(self.reference_)
        scores = np.full(scene.shape[:2], np.nan, dtype=np.float32)
        for rows in self._row_chunks(scene):
            valid = scene.valid[rows]
            pixels = scene.cube[rows][valid].astype(np.float64)
            along = pixels @ unit
            across = np.linalg.norm(pixels - along[:, None] * unit, axis=1)
            scores[rows][valid] = np.arctan2(across, along)
        return scores

    def _row_chunks(self, scene: Scene) -> Iterator[slice]:
        """Blocks of image rows holding about `chunk_pixels` pixels each."""
        height, width, _ = scene.shape
        step = max(1, self.chunk_pixels // width)
        for start in range(0, height, step):
            yield slice(start, min(start + step, height))

    def _sample(self, scene: Scene, count: int) -> npt.NDArray[np.float32]:
        """Up to `max_pixels` valid pixels as an (n, B) array, a seeded draw when there are more."""
        flat = np.flatnonzero(scene.valid)
        if count > self.max_pixels:
            rng = np.random.default_rng(self.random_state)
            flat = np.sort(rng.choice(flat, size=self.max_pixels, replace=False))
        rows, cols = np.divmod(flat, scene.shape[1])
        return np.asarray(scene.cube[rows, cols])
