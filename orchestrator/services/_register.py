"""Offline registration: a scan folder in, a registered scene folder and its record out.

The library function behind `clutterscope register`. The output folder is what
`save_scene` writes (scene.json, cube.hdr ENVI, valid.png, rgb.png, depth.npy and, for a
simulated scan, truth.png: the ToF anomaly mask) plus ``registration.json``: the mode, each
pass's correction or homography, inlier counts, which passes used features or fell back,
warnings, stage timings and, with ground truth, the reprojection error. It is written
atomically: nothing appears at the target unless everything succeeded.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clutterscope.detectors import save_scene
from clutterscope.perception import (
    MODES,
    Mode,
    PerceptionError,
    RegistrationWarning,
    register_scan,
)

from ..common import UserError
from ._detect import staged_output

__all__ = ["RegisterResult", "register"]

RECORD_NAME = "registration.json"


@dataclass(frozen=True)
class RegisterResult:
    """What `register` wrote.

    Attributes:
        out_dir: The registered scene folder.
        record: The registration record (also in ``registration.json``).
    """

    out_dir: Path
    record: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"out": str(self.out_dir), **self.record}


def register(scan_dir: Path, out_dir: Path, *, mode: Mode = "geometric") -> RegisterResult:
    """Register a scan folder and write the scene folder with ``registration.json``.

    Args:
        scan_dir: A scan folder (``clutterscope sim scan`` output or a run's scan folder).
        out_dir: The scene folder to write.
        mode: ``"geometric"`` (default) or ``"homography"`` (the paper's).

    Returns:
        Where it went and the record.

    Raises:
        UserError: For an unknown mode, or a scan that cannot be read or registered (the
            message names the file).
    """
    if mode not in MODES:
        raise UserError(f"unknown registration mode {mode!r}; choose from {', '.join(MODES)}")
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: --out must be a directory")
    try:
        with warnings.catch_warnings():
            # Fallbacks are recorded in registration.json and logged; not printed twice.
            warnings.simplefilter("ignore", RegistrationWarning)
            registered = register_scan(scan_dir, mode=mode)
    except PerceptionError as exc:
        raise UserError(str(exc)) from exc
    record = registered.record
    with staged_output(out_dir) as stage:
        save_scene(registered.scene, stage, truth=registered.truth)
        (stage / RECORD_NAME).write_text(json.dumps(record, indent=1) + "\n")
    return RegisterResult(out_dir, record)
