"""clutterscope.perception: from raw pushbroom passes to one RGB-D-hyperspectral `Scene`.

Calibration (the paper's Eq. 1), band-RGB preprocessing (denoise, Eq. 2 sharpening, CLAHE), the
paper's homography mosaic, depth-aware geometric registration (the default) and warping of
every band onto the ToF frame::

    from clutterscope.perception import register_scan
    registered = register_scan("scan-folder")          # mode="homography" for the paper's
    registered.scene, registered.record
"""

from ._calibration import SATURATION_COUNT, Calibration, calibrate
from ._errors import PerceptionError, RegistrationError, RegistrationWarning, ScanFormatError
from ._features import HomographyFit, Matches, fiducial_matches, fit_homography, sift_matches
from ._geometry import (
    CorrectionFit,
    PoseCorrection,
    PushbroomModel,
    fit_correction,
    tof_world_points,
)
from ._mosaic import Mosaic, build_mosaic, centre_out_order, register_mosaic
from ._preprocess import (
    RGB_WAVELENGTHS_NM,
    Enhancement,
    band_rgb,
    enhance,
    rgb_band_indices,
    to_grey,
    to_uint8,
)
from ._register import MODES, Mode, RegisteredScene, register_scan, reprojection_statistics
from ._scanio import EnviRaw, LineCamera, PassInfo, ScanFolder, ScanTruth, open_envi, open_scan
from ._warp import NO_PASS, PassMap, occlusion_mask, select_passes, tof_uv_errors, warp_cube

__all__ = [
    "MODES",
    "NO_PASS",
    "RGB_WAVELENGTHS_NM",
    "SATURATION_COUNT",
    "Calibration",
    "CorrectionFit",
    "Enhancement",
    "EnviRaw",
    "HomographyFit",
    "LineCamera",
    "Matches",
    "Mode",
    "Mosaic",
    "PassInfo",
    "PassMap",
    "PerceptionError",
    "PoseCorrection",
    "PushbroomModel",
    "RegisteredScene",
    "RegistrationError",
    "RegistrationWarning",
    "ScanFolder",
    "ScanFormatError",
    "ScanTruth",
    "band_rgb",
    "build_mosaic",
    "calibrate",
    "centre_out_order",
    "enhance",
    "fit_correction",
    "fit_homography",
    "occlusion_mask",
    "open_envi",
    "open_scan",
    "register_mosaic",
    "register_scan",
    "reprojection_statistics",
    "rgb_band_indices",
    "select_passes",
    "fiducial_matches",
    "sift_matches",
    "to_grey",
    "to_uint8",
    "tof_uv_errors",
    "tof_world_points",
    "warp_cube",
]
