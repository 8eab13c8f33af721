"""The `Scene`: one registered RGB-D-hyperspectral view of the workcell.

This is the data contract every detector and planner is written against (ARCHITECTURE.md,
"Contracts"). It is deliberately a plain frozen dataclass of numpy arrays: no lazy loading, no
behaviour beyond validation, so a plugin author can build one from anything.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["CameraIntrinsics", "Scene", "SceneError"]


class SceneError(ValueError):
    """A scene's arrays do not fit the `Scene` contract (shape, dtype or values)."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the camera whose pixel grid the scene is on.

    Attributes:
        fx: Focal length along x, in pixels.
        fy: Focal length along y, in pixels.
        cx: Principal point x, in pixels.
        cy: Principal point y, in pixels.
        width: Image width in pixels.
        height: Image height in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def matrix(self) -> npt.NDArray[np.float64]:
        """The 3 x 3 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def pixel_rays(self) -> npt.NDArray[np.float64]:
        """Unit ray directions in the camera frame through every pixel centre, (H, W, 3)."""
        u, v = np.meshgrid(
            np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64)
        )
        rays = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], -1)
        unit: npt.NDArray[np.float64] = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        return unit

    def project(self, camera_points: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Project camera-frame points (N, 3) to pixel coordinates (N, 2), (u, v)."""
        points = np.asarray(camera_points, dtype=np.float64)
        z = points[:, 2]
        u = self.fx * points[:, 0] / z + self.cx
        v = self.fy * points[:, 1] / z + self.cy
        return np.stack([u, v], axis=-1)

    def to_dict(self) -> dict[str, float | int]:
        """A JSON-ready dictionary of the intrinsics."""
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CameraIntrinsics:
        """Build intrinsics from `to_dict`'s output."""
        return cls(
            fx=float(data["fx"]),
            fy=float(data["fy"]),
            cx=float(data["cx"]),
            cy=float(data["cy"]),
            width=int(data["width"]),
            height=int(data["height"]),
        )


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
        _check_plane("valid", self.valid, (height, width), np.bool_)
        if self.rgb is not None:
            _check_plane("rgb", self.rgb, (height, width, 3), np.uint8)
        if self.depth is not None:
            _check_plane("depth", self.depth, (height, width), np.float32)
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


def _check_plane(what: str, array: object, shape: tuple[int, ...], dtype: type[np.generic]) -> None:
    if not isinstance(array, np.ndarray):
        raise SceneError(f"{what} must be a numpy array, got {type(array).__name__}")
    if array.shape != shape:
        raise SceneError(f"{what} must have shape {shape}, got {array.shape}")
    if array.dtype != dtype:
        raise SceneError(f"{what} must be {np.dtype(dtype)}, got {array.dtype}")
