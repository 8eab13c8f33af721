"""clutterscope.core: the plain types and tables every other package builds on.

The bottom layer (numpy and the standard library only, no I/O library, no event loop): the
`Scene` contract and the push `Target`, the ToF camera's pinhole `CameraIntrinsics` and the
pushbroom `LineCamera`, the cell's layout, cameras and fixed frames (`CellGeometry`,
`PassPlan`), the UR3e's tables, the scan and scene folder format, `ClutterscopeError`, the
base of every package's errors, and the checks of the optional dependencies (the extras
`clutterscope[sim]` and `clutterscope[ae]`: `require_installed`, `MissingDependencyError`).
"""

from ._camera import DOWN_R, CameraIntrinsics, LineCamera, look_down_pose
from ._cell import (
    DEFAULT_LINE_CAMERA,
    DEFAULT_TOF_INTRINSICS,
    DEFAULT_TOF_POSITION,
    MAT_THICKNESS,
    WHITE_TILE_CENTRE,
    CellGeometry,
    PassPlan,
    ScanPose,
)
from ._errors import ClutterscopeError, FormatError, MissingDependencyError
from ._folders import (
    SCAN_FILES,
    SCENE_FILES,
    SCENE_MANIFEST,
    ScanCameras,
    ScanFiles,
    cameras_document,
    check_data_size,
    header_wavelengths,
    parse_cameras,
    raw_header,
    read_json_object,
    read_scene_manifest,
    scene_manifest,
    tof_entry,
)
from ._optional import is_installed, optional_dependency, require_installed
from ._scene import Scene, SceneError, Target, check_array
from ._ur3e import (
    ELBOW,
    HOME_JOINTS,
    JOINT_NAMES,
    RAIL_TRAVEL,
    UR3E_DH,
    UR3E_POSITION_LIMITS,
    UR3E_SPEED_LIMITS,
    DhParameters,
    Joints6,
    dh_frames,
)

__all__ = [
    "DEFAULT_LINE_CAMERA",
    "DEFAULT_TOF_INTRINSICS",
    "DEFAULT_TOF_POSITION",
    "DOWN_R",
    "ELBOW",
    "HOME_JOINTS",
    "JOINT_NAMES",
    "MAT_THICKNESS",
    "RAIL_TRAVEL",
    "SCAN_FILES",
    "SCENE_FILES",
    "SCENE_MANIFEST",
    "UR3E_DH",
    "UR3E_POSITION_LIMITS",
    "UR3E_SPEED_LIMITS",
    "WHITE_TILE_CENTRE",
    "CameraIntrinsics",
    "CellGeometry",
    "ClutterscopeError",
    "DhParameters",
    "FormatError",
    "Joints6",
    "LineCamera",
    "MissingDependencyError",
    "PassPlan",
    "ScanCameras",
    "ScanFiles",
    "ScanPose",
    "Scene",
    "SceneError",
    "Target",
    "cameras_document",
    "check_array",
    "check_data_size",
    "dh_frames",
    "header_wavelengths",
    "is_installed",
    "look_down_pose",
    "optional_dependency",
    "parse_cameras",
    "raw_header",
    "read_json_object",
    "read_scene_manifest",
    "require_installed",
    "scene_manifest",
    "tof_entry",
]
