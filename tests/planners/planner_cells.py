"""The simulated cell's geometry as a planner `CellModel`, and synthetic look-down scenes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from clutterscope.detectors import CameraIntrinsics, Scene, Target
from clutterscope.drivers.mock import CellGeometry
from clutterscope.orchestrator.services import simulated_cell_model
from clutterscope.planners import CellModel

CAMERA_HEIGHT = 0.70
IMAGE = (240, 320)
FOCAL = 400.0
SCENE_CENTRE = (0.35, 0.0)
GSD = CAMERA_HEIGHT / FOCAL


def cell_model(**overrides: object) -> CellModel:
    """The planner's model of the simulated cell at the ToF home pose, with overrides."""
    return dataclasses.replace(simulated_cell_model(), **overrides)  # type: ignore[arg-type]


def look_down_scene(heights: np.ndarray, centre: tuple[float, float] = SCENE_CENTRE) -> Scene:
    """A scene seen straight down from CAMERA_HEIGHT above the mat; `heights` above the mat."""
    table = CellGeometry().mat_top
    rows, cols = heights.shape
    intrinsics = CameraIntrinsics(FOCAL, FOCAL, (cols - 1) / 2, (rows - 1) / 2, cols, rows)
    pose = np.eye(4)
    pose[:3, :3] = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    pose[:3, 3] = (centre[0], centre[1], table + CAMERA_HEIGHT)
    return Scene(
        cube=np.zeros((rows, cols, 2), dtype=np.float32),
        wavelengths=np.array([500.0, 600.0]),
        valid=np.ones((rows, cols), dtype=bool),
        depth=(CAMERA_HEIGHT - heights).astype(np.float32),
        intrinsics=intrinsics,
        pose=pose,
    )


def pixel_of(x: float, y: float, centre: tuple[float, float] = SCENE_CENTRE) -> tuple[float, float]:
    """The (u, v) pixel that sees world (x, y) on the mat."""
    rows, cols = IMAGE
    return ((cols - 1) / 2 + (x - centre[0]) / GSD, (rows - 1) / 2 - (y - centre[1]) / GSD)


def target_at(u: float, v: float, label: int = 1, half: float = 3.0) -> Target:
    """A square target centred on (u, v) px."""
    polygon = np.array(
        [[u - half, v - half], [u + half, v - half], [u + half, v + half], [u - half, v + half]]
    )
    return Target(label, 1.0, polygon, (u, v), int((2 * half) ** 2), 1.0)


def pile_with_gap(
    centre_px: tuple[float, float], gap_angle: float, radius: float = 0.06, height: float = 0.04
) -> np.ndarray:
    """Heights (m): a round pile around `centre_px` with one clear channel at `gap_angle`."""
    rows, cols = IMAGE
    v, u = np.mgrid[0:rows, 0:cols].astype(float)
    du, dv = u - centre_px[0], v - centre_px[1]
    heights = np.where(np.hypot(du, dv) * GSD < radius, height, 0.0)
    along = du * math.cos(gap_angle) + dv * math.sin(gap_angle)
    across = -du * math.sin(gap_angle) + dv * math.cos(gap_angle)
    heights[(along > 0) & (np.abs(across) * GSD < 0.02)] = 0.0
    return heights
