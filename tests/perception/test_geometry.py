from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from clutterscope.perception import (
    LineCamera,
    PassInfo,
    PoseCorrection,
    PushbroomModel,
    fit_correction,
    occlusion_mask,
    open_scan,
    tof_uv_errors,
    tof_world_points,
)
from clutterscope.perception._register import _project_map
from clutterscope.sim import look_down_pose

CAMERA = LineCamera(focal_length=1723.0, cx=319.5, width=640, bands=273, line_period=0.06)


def _synthetic_model(lines: int = 400) -> PushbroomModel:
    poses = np.tile(look_down_pose((0.40, 0.0, 0.70)), (lines, 1, 1))
    poses[:, 1, 3] = 0.10 - 0.0006 * np.arange(lines)
    info = PassInfo(0, None, poses[0, :3, :3], poses[:, :3, 3])  # type: ignore[arg-type]
    return PushbroomModel.from_pass(info, CAMERA)


def test_nadir_point_projects_to_the_principal_column_of_its_line() -> None:
    model = _synthetic_model()
    line, col, z = model.project(np.array([[0.40, 0.10 - 0.0006 * 123, 0.0]]))
    np.testing.assert_allclose([line[0], col[0], z[0]], [123.0, 319.5, 0.70], atol=1e-9)


def test_off_the_end_of_the_pass_has_no_line() -> None:
    line, _, _ = _synthetic_model().project(np.array([[0.40, 0.5, 0.0]]))
    assert np.isnan(line[0])


def test_fit_recovers_a_known_correction_despite_outliers() -> None:
    model = _synthetic_model()
    rng = np.random.default_rng(0)
    n = 300
    points = np.stack(
        [rng.uniform(0.30, 0.50, n), rng.uniform(-0.12, 0.08, n), rng.uniform(0.0, 0.10, n)], -1
    )
    truth = PoseCorrection(rail_offset=0.003, speed_scale=0.997, yaw=0.0045, cross_track=-0.0015)
    line, col, _ = model.project(points, truth)
    observed = np.stack([line, col], -1) + rng.normal(0, 0.4, (n, 2))
    outliers = rng.random(n) < 0.25
    observed[outliers] += rng.uniform(-15, 15, (outliers.sum(), 2))
    keep = np.isfinite(observed).all(axis=1)
    fit = fit_correction(model, points[keep], observed[keep])
    assert fit.ok
    got = fit.correction
    assert abs(got.rail_offset - truth.rail_offset) < 2e-4
    assert abs(got.speed_scale - truth.speed_scale) < 5e-4
    assert abs(got.yaw - truth.yaw) < 5e-4
    assert abs(got.cross_track - truth.cross_track) < 2e-4
    assert fit.n_inliers > 0.6 * n


def test_too_few_matches_fall_back_to_nominal() -> None:
    model = _synthetic_model()
    fit = fit_correction(model, np.zeros((5, 3)), np.zeros((5, 2)))
    assert not fit.ok and fit.correction == PoseCorrection() and "matches" in fit.reason


def _true_correction(scan_dir: Path, k: int) -> PoseCorrection:
    error = json.loads((scan_dir / "truth" / "calibration.json").read_text())["passes"][k]["error"]
    # The sim's rail offset is in world y; travel is towards -y. Cross-track is along world x.
    return PoseCorrection(
        rail_offset=-error["rail_offset"],
        speed_scale=error["speed_scale"],
        yaw=error["yaw"],
        cross_track=error["cross_track"],
    )


def test_projection_with_the_true_poses_matches_the_sims_ground_truth(small_scan: Path) -> None:
    scan = open_scan(small_scan)
    truth = scan.load_truth()
    assert truth is not None
    points, ok = tof_world_points(scan.tof_depth, scan.tof_intrinsics, scan.world_T_tof)
    v, u = np.mgrid[0 : ok.shape[0], 0 : ok.shape[1]].astype(np.float32)
    for k, info in enumerate(scan.passes):
        model = PushbroomModel.from_pass(info, scan.line_camera)
        errors = {}
        for name, correction in (("true", _true_correction(small_scan, k)),
                                 ("nominal", PoseCorrection())):  # fmt: skip
            m = _project_map(model, points[ok], ok, correction)
            sel = m.covered(info.raw.lines, info.raw.samples)
            sel &= ~occlusion_mask(m, info.raw.lines, info.raw.samples)
            e = tof_uv_errors(truth.tof_uv[k], m.line[sel], m.col[sel], u[sel], v[sel])
            errors[name] = np.nanpercentile(e, [50, 95])
        print(k, errors)
        # Exact geometry leaves only ToF depth noise (1 mm) and interpolation.
        assert errors["true"][0] < 0.25 and errors["true"][1] < 1.0
        # The recorded (nominal) poses are off by the seeded calibration error.
        assert errors["nominal"][0] > 1.0
