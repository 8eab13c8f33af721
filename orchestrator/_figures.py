"""Figures people would rather look at than read: score heatmaps (matplotlib, headless)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from clutterscope.detectors import Priorities
from clutterscope.planners import PushPlan

__all__ = ["save_heatmap", "save_plans", "save_priorities", "save_stage_figures"]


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

    plt = _pyplot()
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


def save_stage_figures(
    stages: dict[str, npt.NDArray[Any]], rgb: npt.NDArray[np.uint8], folder: Path
) -> dict[str, Path]:
    """Write a detector's intermediate results (its `stages_`) as PNGs; return them by name.

    Known stages get a picture that suits them: `mnf` (H, W, 3) as false colour, `superpixels`
    as boundaries on the colour image, `kmeans_labels` and other integer maps as categories,
    boolean masks in black and white. Other arrays are drawn with a colour scale.
    """
    plt = _pyplot()
    from skimage.segmentation import mark_boundaries

    written: dict[str, Path] = {}
    for name, array in stages.items():
        figure, axes = plt.subplots(figsize=(6.0, 5.0), dpi=110)
        if name == "superpixels":
            axes.imshow(mark_boundaries(rgb, array, color=(1.0, 1.0, 0.0)))  # type: ignore[no-untyped-call]
            title = f"SLIC superpixels ({int(array.max()) + 1})"
        elif array.ndim == 3 and array.shape[2] == 3:
            axes.imshow(_stretch(array))
            title = f"{name}: first three components as RGB"
        elif array.dtype == bool:
            axes.imshow(array, cmap="gray", vmin=0, vmax=1)
            title = f"{name} ({array.mean():.1%} of pixels)"
        elif np.issubdtype(array.dtype, np.integer):
            shown = np.ma.masked_less(array, 0)
            image = axes.imshow(shown, cmap="tab10", vmin=0, vmax=9, interpolation="nearest")
            figure.colorbar(image, ax=axes, fraction=0.046, pad=0.04, label="class by size")
            title = f"{name} (0 = largest; masked: no signal)"
        else:
            image = axes.imshow(np.ma.masked_invalid(array), cmap="viridis")
            figure.colorbar(image, ax=axes, fraction=0.046, pad=0.04)
            title = name
        axes.set_title(title, fontsize=10)
        axes.set_axis_off()
        figure.tight_layout()
        path = folder / f"stage_{name}.png"
        figure.savefig(path)
        plt.close(figure)
        written[name] = path
    return written


def save_priorities(priorities: Priorities, rgb: npt.NDArray[np.uint8], folder: Path) -> Path:
    """The superpixel priority map over the colour image, the chosen targets outlined."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6.5, 5.0), dpi=110)
    axes.imshow(rgb)
    image = priorities.priority_image()
    shown = np.ma.masked_less_equal(image, 0.0)
    overlay = axes.imshow(shown, cmap="inferno", alpha=0.55)
    figure.colorbar(overlay, ax=axes, fraction=0.046, pad=0.04, label="priority (paper 8.2)")
    for rank, target in enumerate(priorities.targets, start=1):
        polygon = np.vstack([target.polygon, target.polygon[:1]])
        axes.plot(polygon[:, 0], polygon[:, 1], color="cyan", linewidth=1.2)
        axes.plot(*target.centroid, marker="+", color="cyan", markersize=10)
        axes.annotate(str(rank), target.centroid, color="white", fontsize=9,
                      xytext=(4, 4), textcoords="offset points")  # fmt: skip
    axes.set_title(f"push targets: top {len(priorities.targets)} superpixels", fontsize=10)
    axes.set_axis_off()
    figure.tight_layout()
    path = folder / "priorities.png"
    figure.savefig(path)
    plt.close(figure)
    return path


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _stretch(array: npt.NDArray[np.floating]) -> npt.NDArray[np.float64]:
    out = np.zeros(array.shape, dtype=np.float64)
    for channel in range(array.shape[2]):
        plane = array[:, :, channel].astype(np.float64)
        finite = plane[np.isfinite(plane)]
        if finite.size:
            low, high = np.percentile(finite, [1.0, 99.0])
            out[:, :, channel] = np.clip((plane - low) / max(high - low, 1e-12), 0.0, 1.0)
    return np.nan_to_num(out)


def save_plans(plans: Sequence[PushPlan], rgb: npt.NDArray[np.uint8], path: Path) -> Path:
    """Push plans on the colour image: every candidate ray faint, the chosen push strong."""
    plt = _pyplot()
    figure, axes = plt.subplots(figsize=(6.5, 5.5), dpi=110)
    axes.imshow(rgb)
    for rank, plan in enumerate(plans, start=1):
        u, v = plan.centroid_px
        length = 40.0
        for angle in plan.candidate_directions:
            axes.plot([u, u + length * np.cos(angle)], [v, v + length * np.sin(angle)],
                      color="white", alpha=0.25, linewidth=0.7)  # fmt: skip
        colour = "lime" if plan.ok else "red"
        if plan.start_px is not None and plan.end_px is not None:
            (u0, v0), (u1, v1) = plan.start_px, plan.end_px
            axes.annotate("", xy=(u1, v1), xytext=(u0, v0),
                          arrowprops={"arrowstyle": "->", "color": colour, "lw": 2.0})  # fmt: skip
        axes.plot(u, v, marker="o", color=colour, markersize=4)
        label = f"{rank}" if plan.ok else f"{rank}: {plan.status.value}"
        axes.annotate(label, (u, v), color=colour, fontsize=8,
                      xytext=(5, -5), textcoords="offset points")  # fmt: skip
    axes.set_title("pushes: candidates (faint) and chosen (arrow)", fontsize=10)
    axes.set_axis_off()
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
    return path
