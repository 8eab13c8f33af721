from __future__ import annotations

import json
import re
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from clutterscope.detectors import load_scene
from clutterscope.orchestrator.cli import main
from clutterscope.perception import (
    RegisteredScene,
    RegistrationError,
    RegistrationWarning,
    ScanFormatError,
    register_scan,
)


@pytest.fixture(scope="module")
def registered(small_scan: Path) -> RegisteredScene:
    return register_scan(small_scan)


def test_default_mode_meets_the_reprojection_bars(registered: RegisteredScene) -> None:
    error = registered.record["reprojection_error_px"]
    print(json.dumps(error))
    assert error["median"] <= 1.0
    assert error["p95"] <= 2.5
    # Objects (the pile, up to 10 cm tall) are held to the same bars.
    assert error["objects"]["pixels"] > 10_000
    assert error["objects"]["p95"] <= 2.5


def test_every_pass_refines_its_geometry_from_features(registered: RegisteredScene) -> None:
    record = registered.record
    assert record["mode"] == "geometric" and record["warnings"] == []
    for p in record["passes"]:
        assert p["used_features"] and p["inliers"] >= 25
        assert set(p["correction"]) >= {"rail_offset", "speed_scale", "yaw", "cross_track"}


def test_scene_follows_the_contract(registered: RegisteredScene) -> None:
    scene = registered.scene
    assert scene.cube.shape == (576, 640, 273) and scene.cube.dtype == np.float32
    assert scene.valid.any() and not scene.valid.all()  # the passes do not cover the frame
    assert scene.rgb is not None and scene.depth is not None and scene.intrinsics is not None
    assert scene.pose is not None
    assert np.all(scene.cube[~scene.valid] == 0.0)
    # Reflectance of a lit scene: mostly between 0 and ~1.2.
    inside = scene.cube[scene.valid][:, 100]
    assert 0.0 < np.median(inside) < 1.2
    assert registered.truth is not None and registered.truth.shape == (576, 640)


def test_homography_mode_records_the_papers_homographies(small_scan: Path) -> None:
    # On these short passes the paper's mosaic may not match the ToF image; the documented
    # fallback (nominal table-plane homographies) is then taken, warned about and recorded.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RegistrationWarning)
        reg = register_scan(small_scan, mode="homography")
    assert reg.record["mode"] == "homography"
    assert len(caught) == len(reg.record["warnings"])
    for p in reg.record["passes"]:
        assert np.asarray(p["homography_pass_to_tof"]).shape == (3, 3)
        assert p["used_features"] or "nominal table-plane homography" in p["fallback"]
    assert reg.record["passes"][0]["mosaic"]["order"] == [1, 0, 2]
    assert "median" in reg.record["reprojection_error_px"]


def test_cli_register_writes_a_scene_folder_detect_reads(
    small_scan: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "scene"
    assert main(["register", str(small_scan), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["mode"] == "geometric" and summary["reprojection_error_px"]["median"] <= 1.0
    record = json.loads((out / "registration.json").read_text())
    assert [p["used_features"] for p in record["passes"]] == [True, True, True]
    loaded = load_scene(out)
    assert loaded.scene.shape == (576, 640, 273) and loaded.truth is not None
    detected = tmp_path / "detect"
    assert main(["detect", str(out), "--out", str(detected), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["auc_roc"] is not None


def test_missing_reference_names_the_file(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan")
    (scan / "white.hdr").unlink()
    with pytest.raises(ScanFormatError, match=re.escape(str(scan / "white.hdr"))):
        register_scan(scan)


def test_cli_reports_bad_input_in_one_line(
    small_scan: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    clone_scan: Callable[..., Path],
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan")
    (scan / "dark.hdr").unlink()
    assert main(["register", str(scan), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "dark.hdr" in err and "no such file" in err
    assert not (tmp_path / "out").exists()


def test_pass_with_a_different_band_count_names_the_file(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan", copy=("pass_1.hdr",))
    header = (scan / "pass_1.hdr").read_text()
    header = re.sub(r"bands = 273", "bands = 272", header)
    header = re.sub(r"wavelength = \{[^}]*\}", "", header, flags=re.S)
    (scan / "pass_1.hdr").write_text(header)
    with pytest.raises(ScanFormatError, match="pass_1.hdr.*272 bands"):
        register_scan(scan)


def test_truncated_pass_names_its_data_file(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan")
    (scan / "pass_0.bil").unlink()
    (scan / "pass_0.bil").write_bytes((small_scan / "pass_0.bil").read_bytes()[:1000])
    with pytest.raises(ScanFormatError, match="pass_0.bil.*truncated"):
        register_scan(scan)


def _move_pass(scan: Path, k: int, dx: float) -> None:
    cameras = json.loads((scan / "cameras.json").read_text())
    for pose in cameras["pushbroom"]["passes"][k]["world_T_camera"]:
        pose[0][3] += dx
    (scan / "cameras.json").write_text(json.dumps(cameras))


def test_pass_with_no_overlap_is_skipped_with_a_warning(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan", copy=("cameras.json",))
    _move_pass(scan, 2, 5.0)  # 5 m away: nothing in the ToF frame
    with pytest.warns(RegistrationWarning, match="pass_2.hdr"):
        reg = register_scan(scan, evaluate=False)
    assert reg.record["passes"][2].get("skipped")
    assert reg.record["pixels_per_pass"][2] == 0
    assert reg.record["pixels_per_pass"][0] > 0 and reg.record["pixels_per_pass"][1] > 0


def test_no_pass_overlapping_at_all_is_an_error(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan", copy=("cameras.json",))
    for k in range(3):
        _move_pass(scan, k, 5.0)
    with pytest.warns(RegistrationWarning), pytest.raises(RegistrationError, match="no pass"):
        register_scan(scan, evaluate=False)


def test_nan_depth_is_no_return_and_leaves_valid(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan", copy=("tof_depth.npy",))
    depth = np.load(scan / "tof_depth.npy")
    depth[250:300, 250:350] = np.nan
    np.save(scan / "tof_depth.npy", depth)
    reg = register_scan(scan, evaluate=False)
    assert not reg.scene.valid[250:300, 250:350].any()
    assert reg.scene.valid.sum() > 25_000
    assert np.isfinite(reg.scene.cube).all()


def test_all_nan_depth_names_the_file(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    scan = clone_scan(small_scan, tmp_path / "scan", copy=("tof_depth.npy",))
    depth = np.full_like(np.load(scan / "tof_depth.npy"), np.nan)
    np.save(scan / "tof_depth.npy", depth)
    with pytest.raises(ScanFormatError, match="tof_depth.npy"):
        register_scan(scan)


def test_nan_in_a_float_reference_names_the_file(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    import spectral.io.envi as envi

    scan = clone_scan(small_scan, tmp_path / "scan")
    for name in ("white.hdr", "white.bil"):
        (scan / name).unlink()
    white = np.asarray(envi.open(str(small_scan / "white.hdr")).load(), dtype=np.float32)
    white[3, 10, 20] = np.nan
    envi.save_image(str(scan / "white.hdr"), white, interleave="bil", ext=".bil", force=True)
    with pytest.raises(ScanFormatError, match="white.hdr.*non-finite"):
        register_scan(scan)


def test_unknown_mode_raises(small_scan: Path) -> None:
    with pytest.raises(ValueError, match="mode"):
        register_scan(small_scan, mode="affine")  # type: ignore[arg-type]


def test_featureless_scene_falls_back_to_nominal_geometry_with_a_warning(
    small_scan: Path, tmp_path: Path, clone_scan: Callable[..., Path]
) -> None:
    import cv2

    scan = clone_scan(small_scan, tmp_path / "scan")
    (scan / "tof_rgb.png").unlink()
    cv2.imwrite(str(scan / "tof_rgb.png"), np.full((576, 640, 3), 128, np.uint8))
    with pytest.warns(RegistrationWarning, match="nominal geometry"):
        reg = register_scan(scan)
    record = reg.record
    assert [p["used_features"] for p in record["passes"]] == [False, False, False]
    assert all("nominal geometry" in p["fallback"] for p in record["passes"])
    assert len(record["warnings"]) == 3
    # The calibrated (nominal) geometry still registers: off by the calibration error only.
    assert reg.scene.valid.sum() > 25_000
    assert record["reprojection_error_px"]["median"] < 10.0
