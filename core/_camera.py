"""Camera models: the ToF camera's pinhole (with optional lens distortion), the pushbroom line.

Frames follow OpenCV: x right, y down, z along the optical axis. The world is the robot base
frame of the cell (x forward over the table, y along the rail, z up); both cameras of the cell
look straight down, camera x along world +x and camera y along world -y (`look_down_pose`),
so the ToF image and a pushbroom mosaic (the rail sweeping towards -y) share one orientation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["DOWN_R", "CameraIntrinsics", "LineCamera", "look_down_pose"]

FloatArray = npt.NDArray[np.float64]

#: Rotation of a downward-looking camera: columns are camera x, y, z in world coordinates.
DOWN_R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
DOWN_R.setflags(write=False)

# Fixed-point iterations that invert the distortion model for `CameraIntrinsics.pixel_rays`
# (OpenCV's `undistortPoints` uses 5 by default; more cost little for one grid).
_UNDISTORT_ITERATIONS = 20


def look_down_pose(position: npt.ArrayLike) -> FloatArray:
    """``world_T_camera`` of a camera at ``position`` (m) looking straight down.

    Args:
        position: (3,) camera centre in the world frame, m.

    Returns:
        (4, 4) homogeneous transform.
    """
    t = np.eye(4)
    t[:3, :3] = DOWN_R
    t[:3, 3] = np.asarray(position, dtype=np.float64)
    return t


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a camera, with OpenCV's lens distortion when it is known.

    Attributes:
        fx: Focal length along x, in pixels.
        fy: Focal length along y, in pixels.
        cx: Principal point x, in pixels.
        cy: Principal point y, in pixels.
        width: Image width in pixels.
        height: Image height in pixels.
        distortion: OpenCV's coefficients ``(k1, k2, p1, p2)`` or ``(k1, k2, p1, p2, k3)``
            (radial k, tangential p), or None for an ideal pinhole. None and all zeros give
            the same rays and projections.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.distortion is not None:
            coefficients = tuple(float(k) for k in self.distortion)
            if len(coefficients) not in (4, 5):
                raise ValueError(
                    "distortion must be (k1, k2, p1, p2) or (k1, k2, p1, p2, k3), got "
                    f"{len(coefficients)} coefficients"
                )
            object.__setattr__(self, "distortion", coefficients)

    @property
    def matrix(self) -> FloatArray:
        """The 3 x 3 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def distortion_coefficients(self) -> FloatArray:
        """(5,) ``(k1, k2, p1, p2, k3)`` as OpenCV's functions take them (zeros when None)."""
        out = np.zeros(5)
        if self.distortion is not None:
            out[: len(self.distortion)] = self.distortion
        return out

    def pixel_rays(self) -> FloatArray:
        """Unit ray directions in the camera frame through every pixel centre, (H, W, 3)."""
        u, v = np.meshgrid(
            np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64)
        )
        x, y = (u - self.cx) / self.fx, (v - self.cy) / self.fy
        if self.distortion is not None:
            x, y = self._undistort(x, y)
        rays = np.stack([x, y, np.ones_like(u)], -1)
        unit: FloatArray = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        return unit

    def project(self, camera_points: npt.ArrayLike) -> FloatArray:
        """Project camera-frame points (N, 3) to pixel coordinates (N, 2), (u, v)."""
        points = np.asarray(camera_points, dtype=np.float64)
        z = points[:, 2]
        if self.distortion is None:
            u = self.fx * points[:, 0] / z + self.cx
            v = self.fy * points[:, 1] / z + self.cy
            return np.stack([u, v], axis=-1)
        x, y = self._distort(points[:, 0] / z, points[:, 1] / z)
        return np.stack([self.fx * x + self.cx, self.fy * y + self.cy], axis=-1)

    def _distort(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Distorted normalised coordinates of ideal ones (OpenCV's model)."""
        k1, k2, p1, p2, k3 = self.distortion_coefficients
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = x * y
        return (
            x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy,
        )

    def _undistort(self, xd: FloatArray, yd: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Ideal normalised coordinates of distorted ones, by fixed-point iteration."""
        k1, k2, p1, p2, k3 = self.distortion_coefficients
        x, y = xd.copy(), yd.copy()
        for _ in range(_UNDISTORT_ITERATIONS):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            xy = x * y
            x = (xd - 2.0 * p1 * xy - p2 * (r2 + 2.0 * x * x)) / radial
            y = (yd - p1 * (r2 + 2.0 * y * y) - 2.0 * p2 * xy) / radial
        return x, y

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary of the intrinsics (``distortion`` only when known)."""
        out: dict[str, Any] = {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }
        if self.distortion is not None:
            out["distortion"] = list(self.distortion)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CameraIntrinsics:
        """Build intrinsics from `to_dict`'s output."""
        distortion = data.get("distortion")
        return cls(
            fx=float(data["fx"]),
            fy=float(data["fy"]),
            cx=float(data["cx"]),
            cy=float(data["cy"]),
            width=int(data["width"]),
            height=int(data["height"]),
            distortion=None if distortion is None else tuple(float(k) for k in distortion),
        )


@dataclass(frozen=True)
class LineCamera:
    """Pushbroom line camera: perspective across the line, a single row along the scan.

    The defaults are the cell's camera (640 px, 273 bands, a 0.26 m swath at 0.7 m, 60 ms
    lines); the simulation renders with it and perception reads it back from a scan folder's
    ``cameras.json``.

    Attributes:
        focal_length: Cross-track focal length, px.
        cx: Principal point along the line, px.
        width: Pixels per line.
        bands: Spectral bands per pixel.
        line_period: Exposure period (and integration time): the time between lines, s.
    """

    focal_length: float = 1723.0
    cx: float = 319.5
    width: int = 640
    bands: int = 273
    line_period: float = 0.060

    def pixel_rays(self) -> FloatArray:
        """Unit ray directions (W, 3) of the line's pixels in the camera frame (y = 0)."""
        j = np.arange(self.width, dtype=np.float64)
        d = np.stack(
            [(j - self.cx) / self.focal_length, np.zeros(self.width), np.ones(self.width)], -1
        )
        return np.asarray(d / np.linalg.norm(d, axis=-1, keepdims=True), dtype=np.float64)

    @property
    def cross_track_fov(self) -> float:
        """Full cross-track field of view, rad."""
        return float(2.0 * np.arctan(self.width / 2.0 / self.focal_length))

    def to_dict(self) -> dict[str, float | int]:
        """A JSON-ready dictionary of the intrinsics."""
        return {
            "focal_length": self.focal_length,
            "cx": self.cx,
            "width": self.width,
            "bands": self.bands,
            "line_period": self.line_period,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LineCamera:
        """Build intrinsics from `to_dict`'s output."""
        return cls(
            focal_length=float(data["focal_length"]),
            cx=float(data["cx"]),
            width=int(data["width"]),
            bands=int(data["bands"]),
            line_period=float(data["line_period"]),
        )
