"""Camera geometry of the simulated cell: the cell's cameras and poses, from `clutterscope.core`.

Frames: the world is the robot base (x forward over the table, y along the rail, z up). Camera
frames follow OpenCV (x right, y down, z along the optical axis). Both cameras look straight
down, with camera x along world +x and camera y along world -y, so the ToF image and a
pushbroom mosaic (rail sweeping towards -y) share one orientation and no mirror flip.

The models (`CameraIntrinsics`, the line camera) and the cell's defaults are the core's, so
that perception reads back exactly what the simulation renders with; `LineCameraIntrinsics`
and `DEFAULT_LINE_INTRINSICS` are the simulation's names for `LineCamera` and
`DEFAULT_LINE_CAMERA`.
"""

from __future__ import annotations

from clutterscope.core import (
    DEFAULT_LINE_CAMERA,
    DEFAULT_TOF_INTRINSICS,
    DEFAULT_TOF_POSITION,
    DOWN_R,
    CameraIntrinsics,
    LineCamera,
    look_down_pose,
)

__all__ = [
    "DEFAULT_LINE_INTRINSICS",
    "DEFAULT_TOF_INTRINSICS",
    "DEFAULT_TOF_POSITION",
    "DOWN_R",
    "CameraIntrinsics",
    "LineCameraIntrinsics",
    "look_down_pose",
]

#: The pushbroom line camera's model (`clutterscope.core.LineCamera`).
LineCameraIntrinsics = LineCamera
#: Default pushbroom camera (640 px, 0.26 m swath at 0.7 m, 60 ms lines).
DEFAULT_LINE_INTRINSICS = DEFAULT_LINE_CAMERA
