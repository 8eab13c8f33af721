"""Loading scenes and ground truth from the formats users have on disk.

Supported scene sources:

- ENVI (`.hdr` + data file, any interleave), read through `spectral`; wavelengths from the
  header, `reflectance scale factor` applied to integer data.
- MATLAB `.mat` in the layout of the public anomaly benchmarks: cube `data` (H, W, B) and,
  when present, ground truth `map` (H, W).
- NumPy `.npy` holding an (H, W, B) cube.
- A scene folder (`scene.json` beside `cube.hdr`, `valid.png` and optional `rgb.png`,
  `depth.npy`, `truth.png`), the format `save_scene` writes and registration produces.

Every failure is a `SceneLoadError` whose message names the file and what is wrong with it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from clutterscope.core import (
    SCENE_FILES,
    SCENE_MANIFEST,
    CameraIntrinsics,
    FormatError,
    Scene,
    SceneError,
    check_data_size,
    header_wavelengths,
    read_scene_manifest,
    scene_manifest,
)

__all__ = [
    "SCENE_SUFFIXES",
    "LoadedScene",
    "SceneLoadError",
    "find_scenes",
    "load_scene",
    "load_truth",
    "save_scene",
]

SCENE_SUFFIXES = (".hdr", ".mat", ".npy")
_ROWS_PER_CHUNK = 64  # rows of a cube touched at once when scanning it for validity


class SceneLoadError(SceneError, FormatError):
    """A scene or ground-truth file cannot be read; `path` names it (`reason` says why)."""


@dataclass(frozen=True, eq=False)
class LoadedScene:
    """A scene as read from disk, with its ground truth when the source carries one.

    Attributes:
        scene: The scene.
        truth: (H, W) bool anomaly ground truth, or None.
        path: Where the scene was read from.
    """

    scene: Scene
    truth: npt.NDArray[np.bool_] | None
    path: Path


def load_scene(path: str | os.PathLike[str]) -> LoadedScene:
    """Read a scene from an ENVI header, a benchmark `.mat`, an `.npy` cube or a scene folder.

    Raises:
        SceneLoadError: If the path is missing, unreadable, truncated, of an unknown type, or
            does not hold a 3-D cube.
    """
    path = Path(path)
    if not path.exists():
        raise SceneLoadError(path, "no such file or directory")
    if path.is_dir():
        return _load_scene_folder(path)
    suffix = path.suffix.lower()
    if suffix == ".hdr":
        cube, wavelengths = _read_envi(path)
        return LoadedScene(_make_scene(path, cube, wavelengths), None, path)
    if suffix == ".mat":
        return _load_mat(path)
    if suffix == ".npy":
        cube = _as_float32_cube(path, _read_npy(path))
        return LoadedScene(_make_scene(path, cube, None), None, path)
    raise SceneLoadError(
        path,
        f"unknown scene format {suffix or '(no suffix)'!r}; expected .hdr, .mat, .npy or a "
        "scene folder",
    )


def load_truth(path: str | os.PathLike[str], shape: tuple[int, int]) -> npt.NDArray[np.bool_]:
    """Read an anomaly ground-truth mask (`.npy`, `.png`, or `map` in a `.mat`).

    Args:
        path: The mask file; nonzero pixels are anomalies.
        shape: (H, W) of the scene the mask belongs to.

    Raises:
        SceneLoadError: If the file is unreadable or the mask's shape is not `shape`.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneLoadError(path, "no such file")
    suffix = path.suffix.lower()
    mask: npt.NDArray[Any]
    if suffix == ".npy":
        mask = _read_npy(path)
    elif suffix in (".png", ".tif", ".tiff", ".bmp"):
        mask = _read_image(path, grayscale=True)
    elif suffix == ".mat":
        variables = _read_mat(path)
        if "map" not in variables:
            raise SceneLoadError(path, f"no ground truth 'map' in {_names(variables)}")
        mask = np.asarray(variables["map"])
    else:
        raise SceneLoadError(path, f"unknown mask format {suffix!r}; expected .npy, .png or .mat")
    if mask.ndim == 3 and mask.shape[2] == 1:
        mask = mask[:, :, 0]
    if mask.shape != tuple(shape):
        raise SceneLoadError(
            path, f"truth mask has shape {mask.shape}, but the scene is {tuple(shape)}"
        )
    return np.asarray(mask != 0, dtype=bool)


def find_scenes(root: str | os.PathLike[str]) -> list[Path]:
    """Every scene under `root`, sorted: scene folders and files with a scene suffix."""
    root = Path(root)
    if not root.is_dir():
        raise SceneLoadError(root, "not a directory")
    found: list[Path] = []
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        here = Path(folder)
        if SCENE_MANIFEST in files:
            found.append(here)
            dirs.clear()  # a scene folder's own cube.hdr is not a separate scene
            continue
        found.extend(here / f for f in files if Path(f).suffix.lower() in SCENE_SUFFIXES)
    return sorted(found)


def save_scene(
    scene: Scene, folder: str | os.PathLike[str], truth: npt.NDArray[np.bool_] | None = None
) -> Path:
    """Write `scene` (and optional ground truth) as a scene folder that `load_scene` reads."""
    import cv2
    import spectral.io.envi as envi

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    metadata: dict[str, Any] = {"description": f"clutterscope scene {scene.name}"}
    if scene.has_wavelengths:
        metadata["wavelength"] = [f"{w:.4f}" for w in scene.wavelengths]
        metadata["wavelength units"] = "nm"
    envi.save_image(
        str(folder / SCENE_FILES["cube"]),
        np.ascontiguousarray(scene.cube),
        dtype=np.float32,
        interleave="bil",
        ext=".img",
        metadata=metadata,
        force=True,
    )
    files = {role: SCENE_FILES[role] for role in ("cube", "valid")}
    cv2.imwrite(str(folder / files["valid"]), scene.valid.astype(np.uint8) * 255)
    if scene.rgb is not None:
        files["rgb"] = SCENE_FILES["rgb"]
        cv2.imwrite(str(folder / files["rgb"]), scene.rgb[:, :, ::-1])
    if scene.depth is not None:
        files["depth"] = SCENE_FILES["depth"]
        np.save(folder / files["depth"], scene.depth)
    if truth is not None:
        files["truth"] = SCENE_FILES["truth"]
        cv2.imwrite(str(folder / files["truth"]), truth.astype(np.uint8) * 255)
    manifest = scene_manifest(scene.name, files, scene.intrinsics, scene.pose)
    (folder / SCENE_MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return folder


# --- readers ------------------------------------------------------------------------------


def _load_scene_folder(folder: Path) -> LoadedScene:
    manifest, files = read_scene_manifest(folder, error=SceneLoadError)
    cube, wavelengths = _read_envi(folder / files["cube"])
    height, width = cube.shape[:2]
    valid = load_truth(folder / files["valid"], (height, width)) if "valid" in files else None
    rgb = None
    if "rgb" in files:
        rgb = _read_image(folder / files["rgb"], grayscale=False)[:, :, ::-1].copy()
    depth = None
    if "depth" in files:
        depth = np.asarray(_read_npy(folder / files["depth"]), dtype=np.float32)
    truth = load_truth(folder / files["truth"], (height, width)) if "truth" in files else None
    intrinsics = manifest.get("intrinsics")
    pose = manifest.get("world_T_camera")
    scene = _make_scene(
        folder,
        cube,
        wavelengths,
        valid=valid,
        rgb=rgb,
        depth=depth,
        intrinsics=CameraIntrinsics.from_dict(intrinsics) if intrinsics else None,
        pose=np.asarray(pose, dtype=np.float64) if pose is not None else None,
        name=str(manifest.get("name", folder.name)),
    )
    return LoadedScene(scene, truth, folder)


def _load_mat(path: Path) -> LoadedScene:
    variables = _read_mat(path)
    if "data" not in variables:
        raise SceneLoadError(path, f"no cube 'data' in {_names(variables)}")
    cube = _as_float32_cube(path, np.asarray(variables["data"]))
    scene = _make_scene(path, cube, None)
    truth = None
    if "map" in variables:
        truth = load_truth(path, scene.shape[:2])
    return LoadedScene(scene, truth, path)


def _read_mat(path: Path) -> dict[str, Any]:
    import scipy.io

    try:
        variables: dict[str, Any] = scipy.io.loadmat(str(path))
    except NotImplementedError as exc:  # scipy says this for MATLAB v7.3 (HDF5) files
        raise SceneLoadError(
            path, "MATLAB v7.3 (HDF5) files are not supported; save as v7"
        ) from exc
    except Exception as exc:  # scipy raises a zoo of types for damaged files
        raise SceneLoadError(path, f"unreadable MATLAB file ({exc})") from exc
    return {k: v for k, v in variables.items() if not k.startswith("__")}


def _read_npy(path: Path) -> npt.NDArray[Any]:
    try:
        array: npt.NDArray[Any] = np.load(path, mmap_mode="r", allow_pickle=False)
        return array
    except Exception as exc:  # ValueError for truncation, OSError, UnpicklingError...
        raise SceneLoadError(path, f"unreadable .npy file ({exc})") from exc


def _read_image(path: Path, *, grayscale: bool) -> npt.NDArray[np.uint8]:
    import cv2

    flags = cv2.IMREAD_GRAYSCALE if grayscale else cv2.IMREAD_COLOR
    image = cv2.imread(str(path), flags)
    if image is None:
        raise SceneLoadError(path, "unreadable image")
    return np.asarray(image, dtype=np.uint8)


def _read_envi(header: Path) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64] | None]:
    import spectral.io.envi as envi

    if not header.is_file():
        raise SceneLoadError(header, "no such file")
    try:
        image = envi.open(str(header))
    except Exception as exc:  # spectral raises its own types and bare exceptions for bad headers
        raise SceneLoadError(header, f"unreadable ENVI header or data file ({exc})") from exc
    data_file = Path(image.filename)
    expected = int(image.offset) + image.nrows * image.ncols * image.nbands * image.sample_size
    check_data_size(data_file, expected, error=SceneLoadError)
    try:
        cube = image.open_memmap(writable=False)
    except Exception as exc:
        raise SceneLoadError(data_file, f"cannot map ENVI data ({exc})") from exc
    scale = image.metadata.get("reflectance scale factor")
    wavelengths = header_wavelengths(image.metadata, header, error=SceneLoadError)
    out = _as_float32_cube(header, cube)
    if scale is not None and not np.issubdtype(cube.dtype, np.floating):
        out /= np.float32(float(scale))
    return out, wavelengths


def _as_float32_cube(path: Path, data: npt.NDArray[Any]) -> npt.NDArray[np.float32]:
    if data.ndim != 3:
        raise SceneLoadError(path, f"expected a 3-D (H, W, B) cube, got shape {data.shape}")
    if not (np.issubdtype(data.dtype, np.number) and not np.iscomplexobj(data)):
        raise SceneLoadError(path, f"cube has non-numeric dtype {data.dtype}")
    if data.dtype == np.float32 and data.flags.c_contiguous:
        return data  # keep a float32 memory map as it is: no copy of a large cube
    return np.ascontiguousarray(data, dtype=np.float32)


def _make_scene(
    path: Path,
    cube: npt.NDArray[np.float32],
    wavelengths: npt.NDArray[np.float64] | None,
    *,
    valid: npt.NDArray[np.bool_] | None = None,
    name: str | None = None,
    **optional: Any,
) -> Scene:
    bands = cube.shape[2]
    if wavelengths is None:
        wavelengths = np.full(bands, np.nan)
    finite = finite_pixels(cube)
    valid = finite if valid is None else (valid & finite)
    try:
        return Scene(
            cube=cube,
            wavelengths=wavelengths,
            valid=valid,
            name=name or path.stem,
            **optional,
        )
    except SceneError as exc:
        raise SceneLoadError(path, str(exc)) from exc


def finite_pixels(cube: npt.NDArray[np.floating[Any]]) -> npt.NDArray[np.bool_]:
    """(H, W) mask of pixels whose every band is finite, computed a block of rows at a time."""
    height, width = cube.shape[:2]
    finite = np.empty((height, width), dtype=bool)
    for rows in _row_blocks(height):
        np.isfinite(cube[rows]).all(axis=2, out=finite[rows])
    return finite


def _row_blocks(height: int) -> Iterator[slice]:
    for start in range(0, height, _ROWS_PER_CHUNK):
        yield slice(start, min(start + _ROWS_PER_CHUNK, height))


def _names(variables: dict[str, Any]) -> str:
    return "variables " + ", ".join(sorted(variables)) if variables else "an empty file"
