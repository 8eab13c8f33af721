from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import spectral.io.envi as envi

from clutterscope.detectors import (
    CameraIntrinsics,
    Scene,
    SceneError,
    SceneLoadError,
    find_scenes,
    load_scene,
    load_truth,
    save_scene,
)
from clutterscope.detectors.testing import make_planted_scene


def write_envi(path: Path, cube: np.ndarray, **metadata) -> Path:
    envi.save_image(str(path), cube, interleave="bil", ext=".img", metadata=metadata, force=True)
    return path


def test_envi_cube_loads_with_its_wavelengths(tmp_path):
    cube = np.random.default_rng(0).random((6, 5, 4)).astype(np.float32)
    header = write_envi(tmp_path / "c.hdr", cube, wavelength=["400", "500", "600", "700"])
    loaded = load_scene(header)
    np.testing.assert_array_equal(loaded.scene.cube, cube)
    np.testing.assert_array_equal(loaded.scene.wavelengths, [400, 500, 600, 700])
    assert loaded.scene.valid.all()
    assert loaded.truth is None


def test_envi_integer_cube_applies_the_reflectance_scale_factor(tmp_path):
    cube = np.full((3, 3, 2), 5000, dtype=np.uint16)
    header = write_envi(tmp_path / "c.hdr", cube, **{"reflectance scale factor": 10000})
    np.testing.assert_allclose(load_scene(header).scene.cube, 0.5)


def test_envi_wavelengths_in_micrometres_become_nanometres(tmp_path):
    cube = np.zeros((2, 2, 2), dtype=np.float32)
    header = write_envi(
        tmp_path / "c.hdr", cube, wavelength=["0.4", "0.9"], **{"wavelength units": "Micrometers"}
    )
    np.testing.assert_allclose(load_scene(header).scene.wavelengths, [400, 900])


def test_truncated_envi_file_is_reported_with_both_sizes(tmp_path):
    header = write_envi(tmp_path / "c.hdr", np.ones((10, 10, 10), dtype=np.float32))
    data = tmp_path / "c.img"
    data.write_bytes(data.read_bytes()[:1000])
    with pytest.raises(SceneLoadError, match="truncated"):
        load_scene(header)


def test_envi_header_without_its_data_file_is_reported(tmp_path):
    header = write_envi(tmp_path / "c.hdr", np.ones((2, 2, 2), dtype=np.float32))
    (tmp_path / "c.img").unlink()
    with pytest.raises(SceneLoadError) as caught:
        load_scene(header)
    assert "c.hdr" in str(caught.value)


def test_benchmark_mat_gives_cube_and_truth(tmp_path):
    cube = np.random.default_rng(1).integers(0, 4000, (8, 7, 5)).astype(np.int16)
    truth = np.zeros((8, 7), dtype=np.uint8)
    truth[2, 3] = 1
    scipy.io.savemat(tmp_path / "s.mat", {"data": cube, "map": truth})
    loaded = load_scene(tmp_path / "s.mat")
    assert loaded.scene.cube.dtype == np.float32
    np.testing.assert_array_equal(loaded.scene.cube, cube)
    assert not loaded.scene.has_wavelengths
    assert loaded.truth is not None and loaded.truth.sum() == 1 and loaded.truth[2, 3]


def test_mat_without_a_cube_names_its_variables(tmp_path):
    scipy.io.savemat(tmp_path / "s.mat", {"hsi": np.zeros((2, 2, 2))})
    with pytest.raises(SceneLoadError, match="no cube 'data' in variables hsi"):
        load_scene(tmp_path / "s.mat")


def test_garbage_mat_file_is_unreadable_not_a_crash(tmp_path):
    (tmp_path / "s.mat").write_bytes(b"MATLAB 5.0 MAT-file" + bytes(200))
    with pytest.raises(SceneLoadError, match="s.mat"):
        load_scene(tmp_path / "s.mat")


def test_npy_cube_is_memory_mapped_when_already_float32(tmp_path):
    np.save(tmp_path / "c.npy", np.ones((4, 4, 3), dtype=np.float32))
    cube = load_scene(tmp_path / "c.npy").scene.cube
    assert isinstance(cube, np.memmap) or isinstance(cube.base, np.memmap)


def test_npy_nan_pixels_are_not_valid(tmp_path):
    cube = np.ones((4, 4, 3), dtype=np.float32)
    cube[1, 2, 0] = np.nan
    np.save(tmp_path / "c.npy", cube)
    valid = load_scene(tmp_path / "c.npy").scene.valid
    assert not valid[1, 2] and valid.sum() == 15


@pytest.mark.parametrize("shape", [(4, 4), (2, 2, 2, 2)])
def test_cube_that_is_not_3d_is_refused(tmp_path, shape):
    np.save(tmp_path / "c.npy", np.ones(shape, dtype=np.float32))
    with pytest.raises(SceneLoadError, match="3-D"):
        load_scene(tmp_path / "c.npy")


def test_truncated_npy_is_reported(tmp_path):
    np.save(tmp_path / "c.npy", np.ones((20, 20, 20), dtype=np.float32))
    data = (tmp_path / "c.npy").read_bytes()
    (tmp_path / "c.npy").write_bytes(data[: len(data) // 2])
    with pytest.raises(SceneLoadError, match="c.npy"):
        load_scene(tmp_path / "c.npy")


def test_missing_file_and_unknown_format_are_reported(tmp_path):
    with pytest.raises(SceneLoadError, match="no such file"):
        load_scene(tmp_path / "absent.npy")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(SceneLoadError, match="unknown scene format"):
        load_scene(tmp_path / "x.txt")
    with pytest.raises(SceneLoadError, match="not a scene folder"):
        load_scene(tmp_path)


def test_truth_of_the_wrong_shape_is_refused(tmp_path):
    np.save(tmp_path / "t.npy", np.zeros((3, 3)))
    with pytest.raises(SceneLoadError, match=r"shape \(3, 3\), but the scene is \(4, 4\)"):
        load_truth(tmp_path / "t.npy", (4, 4))


def test_png_truth_is_nonzero_pixels(tmp_path):
    mask = np.zeros((5, 6), dtype=np.uint8)
    mask[1:3, 2] = 255
    cv2.imwrite(str(tmp_path / "t.png"), mask)
    np.testing.assert_array_equal(load_truth(tmp_path / "t.png", (5, 6)), mask > 0)


def test_scene_folder_round_trips_every_field(tmp_path):
    scene, truth = make_planted_scene(seed=3)
    height, width, _ = scene.shape
    intrinsics = CameraIntrinsics(fx=500, fy=501, cx=20, cy=24, width=width, height=height)
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.2, 0.7]
    depth = np.full((height, width), 0.7, dtype=np.float32)
    full = Scene(
        cube=np.nan_to_num(scene.cube),
        wavelengths=scene.wavelengths,
        valid=scene.valid,
        rgb=scene.rgb,
        depth=depth,
        intrinsics=intrinsics,
        pose=pose,
        name="round-trip",
    )
    folder = save_scene(full, tmp_path / "scene", truth=truth)
    loaded = load_scene(folder)
    back = loaded.scene
    np.testing.assert_allclose(back.cube, full.cube)
    np.testing.assert_allclose(back.wavelengths, full.wavelengths, atol=1e-4)
    np.testing.assert_array_equal(back.valid, full.valid)
    np.testing.assert_array_equal(back.rgb, full.rgb)
    np.testing.assert_array_equal(back.depth, depth)
    assert back.intrinsics == intrinsics
    np.testing.assert_array_equal(back.pose, pose)
    assert back.name == "round-trip"
    np.testing.assert_array_equal(loaded.truth, truth)
    assert json.loads((folder / "scene.json").read_text())["format"] == "clutterscope-scene"


def test_find_scenes_takes_scene_folders_whole(tmp_path):
    scene, truth = make_planted_scene()
    save_scene(Scene(np.nan_to_num(scene.cube), scene.wavelengths, scene.valid), tmp_path / "a")
    np.save(tmp_path / "b.npy", np.zeros((2, 2, 2), np.float32))
    (tmp_path / "notes.txt").write_text("")
    assert find_scenes(tmp_path) == [tmp_path / "a", tmp_path / "b.npy"]


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("cube", np.zeros((2, 2, 2), np.float64), "float32"),
        ("wavelengths", np.array([500.0, 400.0]), "increasing"),
        ("valid", np.ones((2, 3), bool), "valid must have shape"),
        ("rgb", np.zeros((2, 2, 3), np.float32), "rgb must be uint8"),
        ("pose", np.eye(3), "4 x 4"),
    ],
)
def test_scene_refuses_arrays_that_break_the_contract(field, value, message):
    fields = {
        "cube": np.zeros((2, 2, 2), np.float32),
        "wavelengths": np.array([400.0, 500.0]),
        "valid": np.ones((2, 2), bool),
    }
    fields[field] = value
    with pytest.raises(SceneError, match=message):
        Scene(**fields)
