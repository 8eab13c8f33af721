"""Figures people would rather look at than read: score heatmaps (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = ["save_heatmap"]


def save_heatmap(
    scores: npt.NDArray[np.floating],
    path: Path,
    *,
    title: str,
    truth: npt.NDArray[np.bool_] | None = None,
) -> Path:
    """Write an anomaly-score heatmap (with the ground-truth outline, when known) as a PNG.

    The colour scale runs from the 1st to the 99.5th percentile of the finite scores, so one
    extreme pixel cannot wash out the map; NaN (invalid) pixels are drawn grey.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finite = scores[np.isfinite(scores)]
    low, high = np.percentile(finite, [1.0, 99.5]) if finite.size else (0.0, 1.0)
    height, width = scores.shape
    aspect = width / max(height, 1)
    figure, axes = plt.subplots(figsize=(min(4.0 + 5.0 * aspect, 14.0), 5.0), dpi=120)
    cmap = matplotlib.colormaps["inferno"].with_extremes(bad="0.6")
    image = axes.imshow(
        np.ma.masked_invalid(scores), cmap=cmap, vmin=low, vmax=max(high, low + 1e-12)
    )
    if truth is not None and truth.any():
        axes.contour(truth.astype(float), levels=[0.5], colors="cyan", linewidths=0.8)
    axes.set_title(title, fontsize=10)
    axes.set_axis_off()
    figure.colorbar(image, ax=axes, fraction=0.046, pad=0.04, label="anomaly score")
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
    return path
