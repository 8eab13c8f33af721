"""The `Scene`: one registered RGB-D-hyperspectral view of the workcell, and a push `Target`.

This is the data contract every detector and planner is written against
(docs/architecture.md, "Contracts"). It is deliberately a plain frozen dataclass of numpy
arrays: no lazy loading, no behaviour beyond validation, so a plugin author can build one from
anything. A `Target` is what the detectors' superpixel priorities hand the planners: one
region to push, with its outline and centroid in the scene's pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ._camera import CameraIntrinsics
from ._errors import ClutterscopeError

__all__ = ["Scene", "SceneError", "Target", "check_array"]


class SceneError(ClutterscopeError, ValueError):
    """A scene's arrays do not fit the `Scene` contract (shape, dtype or values)."""


@dataclass(frozen=True, eq=False)
class Scene:
    """A hyperspectral cube registered onto one camera's pixel grid.

    Attributes:
        cube: (H, W, B) float32 reflectance. May be a read-only memory map.
        wavelengths: (B,) band centres in nm, strictly increasing; all NaN when the source does
            not say (the remote-sensing benchmark scenes carry no wavelength vector).
        valid: (H, W) bool, True where the cube holds a measurement. Detectors score only these.
        rgb: (H, W, 3) uint8 colour image on the same grid, or None.
        depth: (H, W) float32 depth in metres along the optical axis, or None.
        intrinsics: The pinhole model of the grid's camera, or None.
        pose: (4, 4) `world_T_camera`, the camera pose in the world frame, or None.
        name: A human-readable label (file stem, scenario name), for reports only.
    """

    cube: npt.NDArray[np.float32]
    wavelengths: npt.NDArray[np.float64]
    valid: npt.NDArray[np.bool_]
    rgb: npt.NDArray[np.uint8] | None = None
    depth: npt.NDArray[np.float32] | None = None
    intrinsics: CameraIntrinsics | None = None
    pose: npt.NDArray[np.float64] | None = None
    name: str = field(default="scene")

    def __post_init__(self) -> None:
        cube = self.cube
        if not isinstance(cube, np.ndarray) or cube.ndim != 3:
            shape = getattr(cube, "shape", None)
            raise SceneError(f"cube must be a 3-D (H, W, B) array, got shape {shape}")
        if cube.dtype != np.float32:
            raise SceneError(f"cube must be float32 reflectance, got {cube.dtype}")
        height, width, bands = cube.shape
        if min(height, width, bands) < 1:
            raise SceneError(f"cube has an empty axis: shape {cube.shape}")
        wavelengths = np.asarray(self.wavelengths, dtype=np.float64)
        if wavelengths.shape != (bands,):
            raise SceneError(f"wavelengths must have shape ({bands},), got {wavelengths.shape}")
        known = np.isfinite(wavelengths)
        if known.any() and not (known.all() and np.all(np.diff(wavelengths) > 0)):
            raise SceneError("wavelengths must be strictly increasing nm, or all NaN if unknown")
        object.__setattr__(self, "wavelengths", wavelengths)
        check_array("valid", self.valid, (height, width), np.bool_, error=SceneError)
        if self.rgb is not None:
            check_array("rgb", self.rgb, (height, width, 3), np.uint8, error=SceneError)
        if self.depth is not None:
            check_array("depth", self.depth, (height, width), np.float32, error=SceneError)
        if self.pose is not None:
            pose = np.asarray(self.pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise SceneError(f"pose must be a 4 x 4 transform, got shape {pose.shape}")
            object.__setattr__(self, "pose", pose)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, W, B) of the cube."""
        height, width, bands = self.cube.shape
        return int(height), int(width), int(bands)

    @property
    def has_wavelengths(self) -> bool:
        """Whether the band centres are known."""
        return bool(np.isfinite(self.wavelengths).all())

    def band_nearest(self, wavelength_nm: float) -> int:
        """Index of the band whose centre is nearest `wavelength_nm`.

        Raises:
            SceneError: If the scene's wavelengths are unknown.
        """
        if not self.has_wavelengths:
            raise SceneError(
                f"scene {self.name!r} has no wavelengths to look up {wavelength_nm} nm"
            )
        return int(np.argmin(np.abs(self.wavelengths - wavelength_nm)))


def check_array(
    what: str,
    array: object,
    shape: tuple[int, ...],
    dtype: type[np.generic],
    *,
    error: type[ValueError] = ValueError,
) -> None:
    """Check that `array` is a numpy array of `shape` and `dtype` (a scene's plane, a frame's).

    Raises:
        ValueError: (`error`) Naming `what` and what is wrong with it.
    """
    if not isinstance(array, np.ndarray):
        raise error(f"{what} must be a numpy array, got {type(array).__name__}")
    if array.shape != shape:
        raise error(f"{what} must have shape {shape}, got {array.shape}")
    if array.dtype != dtype:
        raise error(f"{what} must be {np.dtype(dtype)}, got {array.dtype}")


@dataclass(frozen=True)
class Target:
    """One superpixel chosen for a push.

    Attributes:
        label: The superpixel's label in `Priorities.superpixels`.
        priority: Its priority (the paper's section 8.2).
        polygon: (N, 2) outline vertices, (x, y) pixels, closed implicitly.
        centroid: (x, y) pixels, the polygon centroid of section 6.
        n_pixels: Valid pixels in the superpixel.
        mean_score: Mean normalised score over them.
    """

    label: int
    priority: float
    polygon: npt.NDArray[np.float64]
    centroid: tuple[float, float]
    n_pixels: int
    mean_score: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description."""
        return {
            "label": self.label,
            "priority": self.priority,
            "centroid_px": list(self.centroid),
            "n_pixels": self.n_pixels,
            "mean_score": self.mean_score,
            "polygon_px": self.polygon.round(2).tolist(),
        }
