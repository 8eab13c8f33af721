"""The scan and scene folder format: file names, raw ENVI header fields, cameras.json, scene.json.

A scan folder is what the cell (or its simulation) leaves for perception::

    pass_<k>.hdr/.bil   raw pushbroom passes, ENVI BIL uint16 (`raw_header`)
    dark.hdr/.bil       dark reference, lamp off or shutter closed
    white.hdr/.bil      white reference over the Spectralon tile
    tof_rgb.png         the ToF camera's colour image
    tof_depth.npy       its depth, float32 m along the optical axis, 0 = no return
    cameras.json        ToF intrinsics and pose, line-camera intrinsics, wavelengths and per
                        pass its plan, rail positions and line poses (`cameras_document`)
    truth/              ground truth when simulated: tof_anomaly_mask.png,
                        tof_object_ids.npy and, per pass, pass_<k>_<kind>.npy, indexed by
                        index.json (`ScanFiles.truth_index_entry`)

`SCAN_FILES` names them.

A scene folder is one registered `Scene` (`clutterscope.detectors.save_scene` writes it)::

    scene.json          the manifest (`scene_manifest`): name, files, intrinsics, pose
    cube.hdr/.img       the reflectance cube, ENVI float32
    valid.png rgb.png depth.npy truth.png

Reading and writing the arrays needs image and ENVI libraries that this layer does not
import; the packages that do (the simulation's and the run store's writers, perception's and
the detectors' readers) build and check every header, manifest and metadata document here.
Every failure is a `FormatError` (or the subclass a caller passes as ``error``) naming the file.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from ._camera import CameraIntrinsics, LineCamera
from ._errors import FormatError

__all__ = [
    "SCAN_FILES",
    "SCENE_FILES",
    "SCENE_MANIFEST",
    "ScanCameras",
    "ScanFiles",
    "cameras_document",
    "check_data_size",
    "header_wavelengths",
    "parse_cameras",
    "raw_header",
    "read_json_object",
    "read_scene_manifest",
    "scene_manifest",
    "tof_entry",
]

FloatArray = npt.NDArray[np.float64]

_PASS_HEADER = re.compile(r"^pass_(\d+)\.hdr$")
_PASS_FILE = re.compile(r"^pass_\d+\.(hdr|bil)$")


@dataclass(frozen=True)
class ScanFiles:
    """The file names of a scan folder (`SCAN_FILES`); a raw pass's are by its number k.

    Attributes:
        cameras: The camera metadata (`cameras_document`).
        tof_rgb: The ToF camera's colour image.
        tof_depth: Its depth.
        dark: The dark reference's header.
        white: The white reference's header.
        truth: The folder of the ground truth.
        truth_index: The index of the passes' ground truth, in `truth`.
        tof_anomaly_mask: The ToF frame's anomaly mask, in `truth`.
        tof_object_ids: The ToF frame's object ids, in `truth`.
    """

    cameras: str = "cameras.json"
    tof_rgb: str = "tof_rgb.png"
    tof_depth: str = "tof_depth.npy"
    dark: str = "dark.hdr"
    white: str = "white.hdr"
    truth: str = "truth"
    truth_index: str = "index.json"
    tof_anomaly_mask: str = "tof_anomaly_mask.png"
    tof_object_ids: str = "tof_object_ids.npy"

    @staticmethod
    def pass_header(k: int) -> str:
        """The header of raw pass `k`, ``pass_<k>.hdr`` (its data: ``pass_<k>.bil``)."""
        return f"pass_{k}.hdr"

    @staticmethod
    def pass_number(name: str) -> int | None:
        """The k of a raw pass's header name, or None for any other file name."""
        match = _PASS_HEADER.match(name)
        return int(match.group(1)) if match is not None else None

    @staticmethod
    def is_pass_file(name: str) -> bool:
        """Whether `name` is a raw pass's header or data file."""
        return _PASS_FILE.match(name) is not None

    @staticmethod
    def pass_truth(k: int, kind: str) -> str:
        """Pass `k`'s ground truth of one kind, in `truth`: ``pass_<k>_<kind>.npy``."""
        return f"pass_{k}_{kind}.npy"

    def truth_index_entry(self, k: int, kinds: Iterable[str]) -> dict[str, Any]:
        """Pass `k`'s entry of the truth index: its raw header and its truth file by kind."""
        return {
            "pass": k,
            "raw": self.pass_header(k),
            **{kind: self.pass_truth(k, kind) for kind in kinds},
        }


SCAN_FILES = ScanFiles()
"""The file names of a scan folder."""

SCENE_MANIFEST = "scene.json"
#: The files of a scene folder by role (only "cube" and "valid" are always there).
SCENE_FILES: Mapping[str, str] = {
    "cube": "cube.hdr",
    "valid": "valid.png",
    "rgb": "rgb.png",
    "depth": "depth.npy",
    "truth": "truth.png",
}
_SCENE_FORMAT = "clutterscope-scene"
_SCENE_VERSION = 1

_MICROMETRES = ("micrometers", "um", "microns", "µm")


# --- raw ENVI headers --------------------------------------------------------------------------


def raw_header(
    *, lines: int, samples: int, wavelengths: Sequence[float], description: str, decimals: int = 4
) -> dict[str, Any]:
    """The ENVI header fields of a raw pass or reference: BIL, little-endian uint16 counts.

    Args:
        lines: Lines written.
        samples: Pixels per line.
        wavelengths: Band centres, nm, one per band.
        description: The header's description.
        decimals: Decimals of the wavelengths as written.
    """
    return {
        "description": description,
        "samples": samples,
        "lines": lines,
        "bands": len(wavelengths),
        "header offset": 0,
        "data type": 12,  # uint16
        "interleave": "bil",
        "byte order": 0,
        "wavelength units": "Nanometers",
        "wavelength": [f"{w:.{decimals}f}" for w in wavelengths],
    }


def header_wavelengths(
    metadata: Mapping[str, Any],
    header: Path,
    *,
    bands: int | None = None,
    error: type[FormatError] = FormatError,
) -> FloatArray | None:
    """The band centres, nm, an ENVI header's metadata lists, or None when it lists none.

    Micrometres (``wavelength units``) are converted to nm.

    Raises:
        FormatError: (`error`) If the list is not numeric, or does not have `bands` entries.
    """
    if "wavelength" not in metadata:
        return None
    try:
        wavelengths = np.asarray([float(w) for w in metadata["wavelength"]])
    except ValueError as exc:
        raise error(header, f"non-numeric wavelength list ({exc})") from exc
    if bands is not None and len(wavelengths) != bands:
        raise error(header, f"{len(wavelengths)} wavelengths for {bands} bands")
    if str(metadata.get("wavelength units", "nm")).lower() in _MICROMETRES:
        wavelengths = wavelengths * 1000.0
    return wavelengths


def check_data_size(
    data_file: Path, expected: int, *, error: type[FormatError] = FormatError
) -> None:
    """Check that an ENVI data file holds the `expected` bytes its header promises.

    Raises:
        FormatError: (`error`) If it is shorter.
    """
    actual = data_file.stat().st_size
    if actual < expected:
        raise error(
            data_file, f"truncated: the header promises {expected} bytes, the file has {actual}"
        )


# --- cameras.json ------------------------------------------------------------------------------


def read_json_object(path: Path, *, error: type[FormatError] = FormatError) -> dict[str, Any]:
    """A JSON file holding an object (cameras.json, truth/index.json), parsed.

    Raises:
        FormatError: (`error`) If it is missing, not JSON or not an object.
    """
    if not path.is_file():
        raise error(path, "no such file")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise error(path, f"unreadable JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise error(path, "expected a JSON object")
    return data


def tof_entry(intrinsics: CameraIntrinsics, world_T_camera: npt.ArrayLike) -> dict[str, Any]:
    """The ``tof`` entry of cameras.json: the ToF camera's intrinsics and pose."""
    return {
        "intrinsics": intrinsics.to_dict(),
        "world_T_camera": np.asarray(world_T_camera).tolist(),
    }


def cameras_document(
    tof: dict[str, Any],
    *,
    line_camera: LineCamera,
    wavelengths: npt.ArrayLike,
    poses: Literal["nominal", "measured"],
    passes: list[dict[str, Any]],
) -> dict[str, Any]:
    """cameras.json of a scan, its scan-level entries (scenario, seed...) left to the caller.

    Args:
        tof: The `tof_entry`.
        line_camera: The pushbroom's intrinsics.
        wavelengths: Its band centres, nm.
        poses: Whether the passes' line poses are as commanded or as measured.
        passes: Per pass, its plan, rail positions and ``world_T_camera`` of every line; the
            document holds this list itself, so passes appended to it later are in it.
    """
    return {
        "tof": tof,
        "pushbroom": {
            "intrinsics": line_camera.to_dict(),
            "wavelength_nm": np.asarray(wavelengths).tolist(),
            "poses": poses,
            "passes": passes,
        },
    }


@dataclass(frozen=True, eq=False)
class ScanCameras:
    """What a scan's cameras.json says of its cameras.

    Attributes:
        tof_intrinsics: The ToF camera's pinhole intrinsics.
        world_T_tof: (4, 4) its pose.
        line_camera: The pushbroom's intrinsics.
        passes: Per pass, its entry (plan, rail positions, line poses).
    """

    tof_intrinsics: CameraIntrinsics
    world_T_tof: FloatArray  # noqa: N815 -- frames naming
    line_camera: LineCamera
    passes: list[dict[str, Any]]


def parse_cameras(
    metadata: Mapping[str, Any], path: Path, *, error: type[FormatError] = FormatError
) -> ScanCameras:
    """The cameras of a parsed cameras.json (`path` is where it was read from).

    Raises:
        FormatError: (`error`) If an entry is missing or malformed.
    """
    try:
        tof = metadata["tof"]
        pushbroom = metadata["pushbroom"]
        return ScanCameras(
            tof_intrinsics=CameraIntrinsics.from_dict(tof["intrinsics"]),
            world_T_tof=np.asarray(tof["world_T_camera"], dtype=np.float64).reshape(4, 4),
            line_camera=LineCamera.from_dict(pushbroom["intrinsics"]),
            passes=list(pushbroom["passes"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise error(path, f"malformed camera metadata ({exc!r})") from exc


# --- scene.json --------------------------------------------------------------------------------


def scene_manifest(
    name: str,
    files: Mapping[str, str],
    intrinsics: CameraIntrinsics | None,
    world_T_camera: npt.ArrayLike | None,
) -> dict[str, Any]:
    """A scene folder's scene.json: its name, its files by role, the camera and its pose."""
    return {
        "format": _SCENE_FORMAT,
        "version": _SCENE_VERSION,
        "name": name,
        "files": dict(files),
        "intrinsics": intrinsics.to_dict() if intrinsics is not None else None,
        "world_T_camera": (
            np.asarray(world_T_camera).tolist() if world_T_camera is not None else None
        ),
    }


def read_scene_manifest(
    folder: Path, *, error: type[FormatError] = FormatError
) -> tuple[dict[str, Any], dict[str, str]]:
    """A scene folder's parsed scene.json and its files by role (a "cube" among them).

    Raises:
        FormatError: (`error`) If the folder has no scene.json, or it is malformed.
    """
    path = folder / SCENE_MANIFEST
    if not path.is_file():
        raise error(folder, f"a directory, but not a scene folder (no {SCENE_MANIFEST})")
    try:
        manifest = json.loads(path.read_text())
        files: dict[str, str] = manifest["files"]
        if not isinstance(files["cube"], str):  # every scene has one
            raise TypeError(f"the cube's file name is {files['cube']!r}")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise error(path, f"malformed scene manifest: {exc}") from exc
    return manifest, files
