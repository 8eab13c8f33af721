"""Camera geometry for registration: ToF back-projection and the pushbroom projection.

A homography is exact only on a plane. Here every ToF pixel's 3-D point (its depth along the
ray) is projected into each pass through the pass's own camera model: a line camera,
perspective across the line and parallel along it, whose centre moves with the rail. A
point P is seen by the line whose camera plane (camera y = 0) contains it; its column is the
perspective projection of P in that line's frame.

The cell knows the line poses only nominally. `PoseCorrection` is the small parametric
correction that registration solves for from feature matches: rail offset and speed scale
along the travel, camera yaw about the vertical, and a cross-track offset.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares

from clutterscope.core import CameraIntrinsics

from ._scanio import LineCamera, PassInfo

__all__ = [
    "CorrectionFit",
    "PoseCorrection",
    "PushbroomModel",
    "fit_correction",
    "tof_world_points",
]

FloatArray = npt.NDArray[np.float64]

#: Corrections beyond these are not calibration drift but a wrong setup: refuse them.
MAX_RAIL_OFFSET = 0.03  # m
MAX_SPEED_ERROR = 0.02  # relative
MAX_YAW = np.deg2rad(2.0)  # rad
MAX_CROSS_TRACK = 0.015  # m
#: Prior spread of each correction parameter in `PoseCorrection.to_vector` units (mm, per
#: mille, mrad, mm): a few times the calibration drift a cell sees.
PRIOR_SIGMA = np.array([5.0, 5.0, 5.0, 3.0])


@dataclass(frozen=True)
class PoseCorrection:
    """True-minus-nominal geometry of one pass.

    Attributes:
        rail_offset: Shift of every line along the direction of travel, m.
        speed_scale: True over nominal rail travel per line (1 = nominal).
        yaw: Camera rotation about the world vertical, rad (counter-clockwise seen from above).
        cross_track: Camera shift along its nominal x axis (across the track), m.
    """

    rail_offset: float = 0.0
    speed_scale: float = 1.0
    yaw: float = 0.0
    cross_track: float = 0.0

    def to_vector(self) -> FloatArray:
        """Well-scaled parameters for the solver: mm, per mille, mrad, mm."""
        return np.array(
            [
                self.rail_offset * 1e3,
                (self.speed_scale - 1.0) * 1e3,
                self.yaw * 1e3,
                self.cross_track * 1e3,
            ]
        )

    @classmethod
    def from_vector(cls, x: npt.ArrayLike) -> PoseCorrection:
        """Inverse of `to_vector`."""
        v = np.asarray(x, dtype=np.float64)
        return cls(
            rail_offset=float(v[0]) * 1e-3,
            speed_scale=1.0 + float(v[1]) * 1e-3,
            yaw=float(v[2]) * 1e-3,
            cross_track=float(v[3]) * 1e-3,
        )

    def plausible(self) -> bool:
        """Whether the correction is within what calibration drift can explain."""
        return (
            abs(self.rail_offset) <= MAX_RAIL_OFFSET
            and abs(self.speed_scale - 1.0) <= MAX_SPEED_ERROR
            and abs(self.yaw) <= MAX_YAW
            and abs(self.cross_track) <= MAX_CROSS_TRACK
        )

    def to_dict(self) -> dict[str, float]:
        """JSON-ready, SI units (yaw also in degrees)."""
        return {**asdict(self), "yaw_deg": float(np.rad2deg(self.yaw))}


@dataclass(frozen=True, eq=False)
class PushbroomModel:
    """The nominal geometry of one pass and its projection of world points.

    Attributes:
        camera: Line-camera intrinsics.
        world_R_camera: (3, 3) nominal orientation, shared by all lines.
        origin: (3,) nominal camera centre of line 0, m.
        travel: (3,) unit direction of the rail travel.
        rail: (lines,) nominal travel of each line from line 0 along ``travel``, m
            (increasing).
    """

    camera: LineCamera
    world_R_camera: FloatArray  # noqa: N815 (a transform is named by its frames: a_R_b)
    origin: FloatArray
    travel: FloatArray
    rail: FloatArray

    @classmethod
    def from_pass(cls, info: PassInfo, camera: LineCamera) -> PushbroomModel:
        """The model of a pass from its nominal per-line camera centres."""
        centres = info.centres
        span = centres[-1] - centres[0]
        length = float(np.linalg.norm(span))
        if length <= 0.0:
            raise ValueError(f"{info.name}: the rail does not move (all lines at one pose)")
        travel = span / length
        rail = (centres - centres[0]) @ travel
        if not np.all(np.diff(rail) > 0):
            raise ValueError(f"{info.name}: rail positions are not monotonic")
        return cls(camera, info.world_R_camera, centres[0].copy(), travel, rail)

    @property
    def lines(self) -> int:
        """Number of lines."""
        return len(self.rail)

    def project(
        self, points: FloatArray, correction: PoseCorrection = PoseCorrection()
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Pass pixel coordinates of world points.

        Args:
            points: (N, 3) world points, m.
            correction: The pass's geometry correction.

        Returns:
            ``(line, column, z)`` each (N,): fractional line index (NaN outside the pass's
            lines), fractional column, and depth along the line camera's axis, m.
        """
        c, s = np.cos(correction.yaw), np.sin(correction.yaw)
        yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        rot = yaw @ self.world_R_camera
        origin = self.origin + correction.cross_track * self.world_R_camera[:, 0]
        # Component-wise arithmetic: (N, 3) @ (3, 3) products are slow in numpy for large N.
        x = points[:, 0] - origin[0]
        y = points[:, 1] - origin[1]
        zz = points[:, 2] - origin[2]
        ry, t = rot[:, 1], self.travel
        # The line whose camera plane holds P: r_y . (P - c(s)) = 0 with c(s) = origin + s t.
        travel = (x * ry[0] + y * ry[1] + zz * ry[2]) / float(ry @ t)
        nominal = (travel - correction.rail_offset) / correction.speed_scale
        idx = np.arange(self.lines, dtype=np.float64)
        line = np.interp(nominal, self.rail, idx, left=np.nan, right=np.nan)
        x -= travel * t[0]
        y -= travel * t[1]
        zz -= travel * t[2]
        cam_x = x * rot[0, 0] + y * rot[1, 0] + zz * rot[2, 0]
        z = x * rot[0, 2] + y * rot[1, 2] + zz * rot[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            col = self.camera.focal_length * cam_x / z + self.camera.cx
        col = np.where(z > 0, col, np.nan)
        return line, col, z

    def table_homography(
        self, tof: CameraIntrinsics, world_T_tof: FloatArray, z: float
    ) -> FloatArray:
        """Pass-pixel -> ToF-pixel homography of the nominal geometry on the plane world z.

        The fallback of the homography mode for a pass that features cannot place.
        """
        lines = np.linspace(0, self.lines - 1, 12)
        cols = np.linspace(0, self.camera.width - 1, 12)
        grid_l, grid_c = np.meshgrid(lines, cols, indexing="ij")
        ll, cc = grid_l.ravel(), grid_c.ravel()
        centres = (
            self.origin + np.interp(ll, np.arange(self.lines), self.rail)[:, None] * self.travel
        )
        rays = (
            np.stack(
                [
                    (cc - self.camera.cx) / self.camera.focal_length,
                    np.zeros_like(cc),
                    np.ones_like(cc),
                ],
                -1,
            )
            @ self.world_R_camera.T
        )
        t = (z - centres[:, 2]) / rays[:, 2]
        world = centres + t[:, None] * rays
        cam = (world - world_T_tof[:3, 3]) @ world_T_tof[:3, :3]
        uv = tof.project(cam)
        src = np.stack([cc, ll], -1)
        H, _ = cv2.findHomography(src.astype(np.float32), uv.astype(np.float32), 0)
        return np.asarray(H, dtype=np.float64)


def tof_world_points(
    depth: npt.NDArray[np.float32], intrinsics: CameraIntrinsics, world_T_camera: FloatArray
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """World point of every ToF pixel from its depth along the optical axis.

    Args:
        depth: (H, W) depth, m (0 = no return).
        intrinsics: ToF pinhole intrinsics.
        world_T_camera: (4, 4) ToF pose.

    Returns:
        ``(points (H, W, 3), valid (H, W))``; points where depth is invalid are NaN.
    """
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    z = depth.astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, np.nan)
    cam = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], -1
    )
    world = cam @ world_T_camera[:3, :3].T + world_T_camera[:3, 3]
    return world, valid


@dataclass(frozen=True, eq=False)
class CorrectionFit:
    """Result of `fit_correction`.

    Attributes:
        correction: The solved correction (nominal when ``ok`` is False).
        n_matches: Correspondences offered.
        n_inliers: Correspondences within the inlier threshold at the solution.
        rms: RMS scaled residual of the inliers.
        ok: Whether the fit is trusted (enough inliers, plausible parameters).
        reason: Why not, when not.
    """

    correction: PoseCorrection
    n_matches: int
    n_inliers: int
    rms: float
    ok: bool
    reason: str = ""


def fit_correction(
    model: PushbroomModel,
    points: FloatArray,
    observed: FloatArray,
    *,
    min_inliers: int = 25,
    threshold: float = 2.0,
    scale: tuple[float, float] = (1.0, 1.0),
) -> CorrectionFit:
    """Solve a pass's `PoseCorrection` from 3-D points and the pass pixels they appear at.

    Robust least squares (``scipy.optimize.least_squares``, soft-L1 loss) on the line and
    column residuals, twice: from the nominal geometry with a wide loss scale, then on the
    inliers of that solution with a tight one.

    Args:
        model: The pass's nominal model.
        points: (N, 3) world points of matched ToF pixels.
        observed: (N, 2) matched pass pixel (line, column).
        min_inliers: The fewest inliers for a trusted fit.
        threshold: Inlier threshold on the scaled residual norm.
        scale: Factors turning line and column residuals into one unit; the ToF pixel
            (pass pitch over ToF pitch, along and across) makes the fit isotropic on the
            ground and the threshold mean the same in both directions.

    Returns:
        The fit; ``ok`` is False (and the correction nominal) when it is not trusted.
    """
    n = len(points)
    nominal = PoseCorrection()
    if n < min_inliers:
        return CorrectionFit(nominal, n, 0, float("nan"), False, f"only {n} matches")

    def residuals(x: FloatArray, pts: FloatArray, obs: FloatArray) -> FloatArray:
        line, col, _z = model.project(pts, PoseCorrection.from_vector(x))
        r = np.concatenate([(line - obs[:, 0]) * scale[0], (col - obs[:, 1]) * scale[1]])
        # A point pushed off the pass's ends has no line: a large, finite residual.
        r = np.where(np.isfinite(r), r, 50.0)
        # A weak prior towards the nominal geometry keeps parameters the matches barely
        # constrain (the speed scale of a short pass) from wandering.
        return np.concatenate([r, x / PRIOR_SIGMA])

    x = np.zeros(4)
    keep = np.ones(n, dtype=bool)
    for f_scale in (4.0, 1.0, 0.5):
        if keep.sum() < min_inliers:
            break
        sol = least_squares(
            residuals, x, loss="soft_l1", f_scale=f_scale, args=(points[keep], observed[keep])
        )
        x = sol.x
        r = residuals(x, points, observed)[: 2 * n].reshape(2, -1)
        norm = np.hypot(r[0], r[1])
        keep = norm < max(threshold, 2.0 * f_scale)
    correction = PoseCorrection.from_vector(x)
    r = residuals(x, points, observed)[: 2 * n].reshape(2, -1)
    norm = np.hypot(r[0], r[1])
    inliers = norm < threshold
    n_in = int(inliers.sum())
    rms = float(np.sqrt(np.mean(norm[inliers] ** 2))) if n_in else float("nan")
    if n_in < min_inliers:
        return CorrectionFit(nominal, n, n_in, rms, False, f"only {n_in} inliers of {n} matches")
    if not correction.plausible():
        return CorrectionFit(
            nominal, n, n_in, rms, False, f"implausible correction {correction.to_dict()}"
        )
    return CorrectionFit(correction, n, n_in, rms, True)
