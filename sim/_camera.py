"""Camera geometry of the simulated cell: pinhole ToF camera, pushbroom line camera, poses.

Frames: the world is the robot base (x forward over the table, y along the rail, z up). Camera
frames follow OpenCV (x right, y down, z along the optical axis). Both cameras look straight
down, with camera x along world +x and camera y along world -y, so the ToF image and a
pushbroom mosaic (rail sweeping towards -y) share one orientation and no mirror flip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

# The pinhole model is the Scene contract's own; the simulation renders onto it.
from clutterscope.detectors import CameraIntrinsics

__all__ = [
    "DEFAULT_LINE_INTRINSICS",
    "DEFAULT_TOF_INTRINSICS",
    "DEFAULT_TOF_POSITION",
    "CameraIntrinsics",
    "LineCameraIntrinsics",
    "look_down_pose",
]

FloatArray = npt.NDArray[np.float64]

#: Rotation of a downward-looking camera: columns are camera x, y, z in world coordinates.
DOWN_R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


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
class LineCameraIntrinsics:
    """Pushbroom line camera: perspective across the line, a single row along the scan.

    Attributes:
        focal_length: cross-track focal length, px.
        cx: principal point along the line, px.
        width: pixels per line.
        bands: spectral bands per pixel.
        line_period: exposure period (and integration time), s.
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


#: Default ToF camera: 640 x 576 (the Azure Kinect's NFOV mode), 0.70 m x 0.63 m footprint at
#: 0.7 m, 1.1 mm per pixel.
DEFAULT_TOF_INTRINSICS = CameraIntrinsics(
    fx=640.0, fy=640.0, cx=319.5, cy=287.5, width=640, height=576
)
#: ToF camera position at the arm's home pose, m (0.7 m above the table).
DEFAULT_TOF_POSITION = (0.40, -0.06, 0.70)
#: Default pushbroom camera (640 px, 0.26 m swath at 0.7 m, 60 ms lines).
DEFAULT_LINE_INTRINSICS = LineCameraIntrinsics()
