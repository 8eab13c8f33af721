"""clutterscope.sim: the simulated workcell (physics, materials and spectra, rendering, truth).

A seeded :class:`PileWorld` holds one scenario of the paper's section 7 in a headless pybullet
server; :func:`render_tof` and :func:`render_pass` render the ToF RGB-D frame and raw
pushbroom lines from it; :func:`write_scan` writes a whole scan as the real cell would.
"""

from clutterscope.core import MAT_THICKNESS, PassPlan

from ._camera import (
    DEFAULT_LINE_INTRINSICS,
    DEFAULT_TOF_INTRINSICS,
    DEFAULT_TOF_POSITION,
    CameraIntrinsics,
    LineCameraIntrinsics,
    look_down_pose,
)
from ._materials import Material, earthlib_spectrum, get_material, list_materials, prospect_leaf
from ._physics import (
    FIRST_OBJECT_ID,
    MISS_ID,
    TABLE_ID,
    WHITE_TILE_ID,
    PileWorld,
    SimObject,
    list_scenarios,
)
from ._render import (
    LAMP_POSITION,
    MAX_COUNT,
    PassTruth,
    PushbroomSensor,
    ToFFrame,
    default_passes,
    material_classes,
    render_line,
    render_pass,
    render_tof,
    white_reference_lines,
)
from ._scan import PoseError, ScanResult, draw_pose_errors, write_scan
from ._spectra import (
    CAMERA_WAVELENGTHS,
    LAMP_WARMUP_TIME_CONSTANT,
    RGB_BAND_INDICES,
    camera_throughput,
    delta_e,
    lamp_spectrum,
    linear_rgb_from_reflectance,
    planck,
    reflectance_to_lab,
    rgb_from_reflectance,
    spectral_angle,
    warm_fraction_after,
)

__all__ = [
    "CAMERA_WAVELENGTHS",
    "DEFAULT_LINE_INTRINSICS",
    "DEFAULT_TOF_INTRINSICS",
    "DEFAULT_TOF_POSITION",
    "FIRST_OBJECT_ID",
    "LAMP_POSITION",
    "LAMP_WARMUP_TIME_CONSTANT",
    "MAT_THICKNESS",
    "MAX_COUNT",
    "MISS_ID",
    "RGB_BAND_INDICES",
    "TABLE_ID",
    "WHITE_TILE_ID",
    "CameraIntrinsics",
    "LineCameraIntrinsics",
    "Material",
    "PassPlan",
    "PassTruth",
    "PoseError",
    "PileWorld",
    "PushbroomSensor",
    "ScanResult",
    "SimObject",
    "ToFFrame",
    "camera_throughput",
    "default_passes",
    "delta_e",
    "draw_pose_errors",
    "earthlib_spectrum",
    "get_material",
    "lamp_spectrum",
    "linear_rgb_from_reflectance",
    "list_materials",
    "list_scenarios",
    "look_down_pose",
    "material_classes",
    "planck",
    "prospect_leaf",
    "reflectance_to_lab",
    "render_line",
    "render_pass",
    "render_tof",
    "rgb_from_reflectance",
    "spectral_angle",
    "warm_fraction_after",
    "white_reference_lines",
    "write_scan",
]
