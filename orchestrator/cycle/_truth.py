"""Ground truth for a cycle on a simulated cell: which ToF pixels show an anomaly.

The cycle's stages ask a `TruthSource` for what only a simulation knows: the anomaly mask and
object ids of a ToF view (written to the scan's ``truth/``, scored against by detect) and the
exposure measure of the paper's Table 1 (visible anomaly pixels, before and after the
pushes; docs/method.md, "Exposure measurement").
`SimulatedTruth` answers from a `SimulatedCell`'s physics world; the lead's bus-backed source
answers over Zenoh. A real cell has no truth source and the stages skip every truth output.

`PassTruthSource` adds the per-pass map from each pushbroom pixel to the ToF pixel its surface
point projects to, which perception needs to report the registration's reprojection error; it
costs one extra ray cast per line, so the stages ask for it only when configured to.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from clutterscope.core import CameraIntrinsics, LineCamera

if TYPE_CHECKING:
    from clutterscope.drivers.mock import SimulatedCell

__all__ = ["PassTruthSource", "SimulatedTruth", "ToFTruth", "TruthSource"]

FloatArray = npt.NDArray[np.float64]

# Lines ray-cast per batch for the pass truth: bounds the working memory (640 rays a line).
_TRUTH_BLOCK_LINES = 64


@dataclass(frozen=True, eq=False)
class ToFTruth:
    """Ground truth of one ToF view.

    Attributes:
        anomaly_mask: (H, W) bool, pixels that show an anomalous object.
        object_ids: (H, W) int32 object id per pixel (simulation ids: 0 table and mat, 1 the
            white tile, >= 2 pile objects, -1 no hit).
    """

    anomaly_mask: npt.NDArray[np.bool_]
    object_ids: npt.NDArray[np.int32]

    @property
    def anomaly_pixels(self) -> int:
        """How many pixels show an anomaly (the exposure measure of the paper's Table 1)."""
        return int(np.count_nonzero(self.anomaly_mask))


@runtime_checkable
class TruthSource(Protocol):
    """Ground truth of a simulated cell, for the stages' truth outputs and measures."""

    async def tof_truth(
        self,
        world_T_camera: npt.ArrayLike,
        intrinsics: CameraIntrinsics,
    ) -> ToFTruth:
        """Anomaly mask and object ids of the view from `world_T_camera` (4, 4)."""
        ...

    async def visible_anomaly_pixels(self) -> int:
        """Anomaly pixels in the ToF home view, counted as ``clutterscope sim scan`` does."""
        ...

    async def describe(self) -> dict[str, Any]:
        """What is simulated: ``{"scenario": name, "seed": int}``."""
        ...


@runtime_checkable
class PassTruthSource(TruthSource, Protocol):
    """A truth source that also maps pushbroom pixels to the ToF frame."""

    async def pass_tof_uv(
        self,
        line_poses: npt.ArrayLike,
        line_intrinsics: LineCamera,
        world_T_tof: npt.ArrayLike,
        tof_intrinsics: CameraIntrinsics,
    ) -> npt.NDArray[np.float32]:
        """(lines, samples, 2) ToF pixel (u, v) each line pixel's surface point projects to.

        NaN where the line pixel's ray hits nothing.
        """
        ...


class SimulatedTruth:
    """Ground truth from a `SimulatedCell`'s physics world.

    The ray casts run in a worker thread so the event loop keeps serving; the stages await
    each call with the devices idle, so nothing else drives the world meanwhile.

    Args:
        cell: The simulated cell (entered or not; its world must be open).
    """

    def __init__(self, cell: SimulatedCell) -> None:
        self._cell = cell

    def __repr__(self) -> str:
        return f"SimulatedTruth({self._cell!r})"

    async def tof_truth(
        self,
        world_T_camera: npt.ArrayLike,
        intrinsics: CameraIntrinsics,
    ) -> ToFTruth:
        """Anomaly mask and object ids of the view from `world_T_camera` (4, 4).

        Raises:
            ValueError: If `world_T_camera` is not a (4, 4) array.
        """
        pose = _pose(world_T_camera, "world_T_camera")
        world = self._cell.world

        def cast() -> ToFTruth:
            ids = np.asarray(world.id_image(intrinsics, pose), dtype=np.int32)
            mask = np.isin(ids, sorted(world.anomaly_ids()))
            return ToFTruth(anomaly_mask=mask, object_ids=ids)

        # On the world's own thread: pybullet is used from that thread only.
        return await self._cell.run_in_world(cast)

    async def visible_anomaly_pixels(self) -> int:
        """Anomaly pixels in the ToF home view (`PileWorld.visible_anomaly_pixels`)."""
        return await self._cell.run_in_world(lambda: self._cell.world.visible_anomaly_pixels())

    async def describe(self) -> dict[str, Any]:
        """``{"scenario": name, "seed": int}`` of the cell's world."""
        world = self._cell.world
        return {"scenario": world.scenario, "seed": int(world.seed)}

    async def pass_tof_uv(
        self,
        line_poses: npt.ArrayLike,
        line_intrinsics: LineCamera,
        world_T_tof: npt.ArrayLike,
        tof_intrinsics: CameraIntrinsics,
    ) -> npt.NDArray[np.float32]:
        """Ray-cast every line's pixels at its pose and project the hits into the ToF frame.

        Raises:
            ValueError: If `line_poses` is not (lines, 4, 4) or `world_T_tof` not (4, 4).
        """
        poses = np.asarray(line_poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise ValueError(f"line_poses must be (lines, 4, 4), got {poses.shape}")
        tof = _pose(world_T_tof, "world_T_tof")
        world = self._cell.world
        rays = line_intrinsics.pixel_rays()

        def cast() -> npt.NDArray[np.float32]:
            out = np.empty((len(poses), line_intrinsics.width, 2), dtype=np.float32)
            for start in range(0, len(poses), _TRUTH_BLOCK_LINES):
                block = poses[start : start + _TRUTH_BLOCK_LINES]
                # Each line's own orientation: measured poses need not share one.
                dirs = np.einsum("lij,pj->lpi", block[:, :3, :3], rays)
                origins = np.broadcast_to(block[:, None, :3, 3], dirs.shape)
                points, _ids, _normals = world.ray_cast(origins.reshape(-1, 3), dirs.reshape(-1, 3))
                camera = (points - tof[:3, 3]) @ tof[:3, :3]
                uv = tof_intrinsics.project(camera).reshape(len(block), -1, 2)
                out[start : start + len(block)] = uv
            return out

        # On the world's own thread: pybullet is used from that thread only.
        return await self._cell.run_in_world(cast)


def _pose(value: npt.ArrayLike, name: str) -> FloatArray:
    pose = np.asarray(value, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) transform, got shape {pose.shape}")
    return pose
