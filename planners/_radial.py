"""`RadialPushPlanner`: the paper's minimum-volume radial pushes (paper.md section 6).

For each target, straight pushes of `push_length` radiate from its polygon centroid every
2 pi / `n_directions` (pi / 12 by default). Each is scored by the clutter volume it crosses: the
height above the table plane, sampled per pixel along the path and across the gripper's width,
integrated with a double trapezoidal rule (`numpy.trapezoid`). The least-volume push is kept;
its start slides back along the same line, away from the push direction, until the gripper's
footprint is in open space. Both ends are back-projected to the world through the scene's
intrinsics, depth and pose, and the tip is planned there at `clearance` above the table:
approach (joint space, rail included) to `approach_offset` above the start, straight descent,
straight push, retract and return (joint space) to where the arm and rail started. A push the
arm cannot reach, or that fails the safety check, is refused with a status; nothing is
approximated.

Pixel directions are image angles: atan2(dv, du) with u along the image columns and v down
the rows.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from clutterscope.detectors import Scene, Target

from ._kinematics import CellModel, FloatArray
from ._safety import SafetyEnvelope, check_plan
from ._trajectory import Segment, SegmentError, Trajectory, concatenate, joint_move, straight_line

__all__ = ["PlanStatus", "PushPlan", "RadialPushPlanner", "height_map", "swept_volumes"]


class PlanStatus(enum.Enum):
    """Outcome of planning one push."""

    OK = "ok"
    """A safe plan with a trajectory."""
    OUT_OF_IMAGE = "out_of_image"
    """Every candidate push leaves the depth image, or its ends have no valid depth."""
    NO_OPEN_SPACE = "no_open_space"
    """No open space for the gripper within `max_start_distance` behind the target."""
    OUT_OF_REACH = "out_of_reach"
    """A waypoint is out of reach of the arm even with the rail in line (or at its end)."""
    TRAJECTORY_FAILED = "trajectory_failed"
    """ruckig found no profile for a segment."""
    UNSAFE = "unsafe"
    """The trajectory failed `check_plan`."""


@dataclass(frozen=True, eq=False)
class PushPlan:
    """One planned (or refused) push.

    Attributes:
        label: The target's superpixel label.
        status: `PlanStatus.OK`, or why the push was refused.
        reasons: Human-readable reasons when refused.
        centroid_px: The target's centroid, (u, v) px.
        direction: Image angle of the chosen push, rad (NaN if none was chosen).
        volume: Clutter volume the chosen push crosses, m^3 (inf if none).
        candidate_directions: (n_directions,) image angles of all candidates, rad.
        candidate_volumes: (n_directions,) their volumes, m^3 (inf where a push leaves the
            image).
        start_px: Push start (after the open-space search), (u, v) px, or None.
        end_px: Push end, (u, v) px, or None.
        start_world: World tip position at the push start (at `clearance`), m, or None.
        end_world: World tip position at the push end, m, or None.
        rail_position: Rail position during the push, m (NaN if none).
        trajectory: The sampled trajectory when planned, else None.
    """

    label: int
    status: PlanStatus
    reasons: tuple[str, ...]
    centroid_px: tuple[float, float]
    direction: float
    volume: float
    candidate_directions: FloatArray
    candidate_volumes: FloatArray
    start_px: tuple[float, float] | None = None
    end_px: tuple[float, float] | None = None
    start_world: FloatArray | None = None
    end_world: FloatArray | None = None
    rail_position: float = math.nan
    trajectory: Trajectory | None = None

    @property
    def ok(self) -> bool:
        """Whether the plan may be executed."""
        return self.status is PlanStatus.OK


def height_map(scene: Scene, table_height: float) -> FloatArray:
    """Height of every depth pixel above the table plane, m (NaN without valid depth).

    Each pixel is back-projected with its depth (along the optical axis) through the
    intrinsics and `scene.pose` (world_T_camera); its world z minus `table_height` is the
    height. For a camera looking straight down this is table depth minus pixel depth.

    Raises:
        ValueError: If the scene has no depth, intrinsics or pose.
    """
    if scene.depth is None or scene.intrinsics is None or scene.pose is None:
        raise ValueError("push planning needs the scene's depth, intrinsics and pose")
    k = scene.intrinsics
    depth = np.asarray(scene.depth, dtype=float)
    v, u = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]].astype(float)
    world_R_camera, camera_in_world = scene.pose[:3, :3], scene.pose[:3, 3]
    # World z of depth * ((u - cx) / fx, (v - cy) / fy, 1), only the third row of the rotation.
    r = world_R_camera[2]
    z = camera_in_world[2] + depth * (r[0] * (u - k.cx) / k.fx + r[1] * (v - k.cy) / k.fy + r[2])
    valid = np.isfinite(depth) & (depth > 0.0)
    return np.where(valid, z - table_height, np.nan)


def swept_volumes(
    heights: FloatArray,
    origin_px: tuple[float, float],
    directions: FloatArray,
    length_px: FloatArray,
    width_px: FloatArray,
    length: float,
    width: float,
) -> FloatArray:
    """Volume under `heights` swept by straight pushes from `origin_px`, m^3 each.

    The rectangle of `length` by `width` metres (`length_px[i]` by `width_px[i]` pixels for
    direction i) is sampled at about one pixel along and across; heights (negatives and NaN
    taken as 0) are interpolated bilinearly and integrated with the trapezoidal rule across
    the width, then along the length.

    Returns:
        (n,) volumes, inf where the rectangle leaves the image.
    """
    rows, cols = heights.shape
    along = max(int(math.ceil(float(np.max(length_px)))), 1) + 1
    across = max(int(math.ceil(float(np.max(width_px)))), 1) + 1
    s = np.linspace(0.0, 1.0, along)
    t = np.linspace(-0.5, 0.5, across)
    du, dv = np.cos(directions), np.sin(directions)
    # (n, along, across) sample positions in pixels.
    s_px = s[None, :, None] * length_px[:, None, None]
    t_px = t[None, None, :] * width_px[:, None, None]
    u = origin_px[0] + s_px * du[:, None, None] - t_px * dv[:, None, None]
    v = origin_px[1] + s_px * dv[:, None, None] + t_px * du[:, None, None]
    inside = np.all((u >= 0) & (u <= cols - 1) & (v >= 0) & (v <= rows - 1), axis=(1, 2))
    filled = np.clip(np.nan_to_num(heights, nan=0.0), 0.0, None)
    h = ndimage.map_coordinates(filled, [v.ravel(), u.ravel()], order=1, mode="nearest")
    h = h.reshape(u.shape)
    volumes = np.trapezoid(
        np.trapezoid(h, dx=width / (across - 1), axis=2), dx=length / (along - 1), axis=1
    )
    return np.where(inside, volumes, np.inf)


def _metres_per_pixel(scene: Scene, table_height: float, px: tuple[float, float]) -> FloatArray:
    """Ground sampling (metres per pixel along u and along v) on the table plane at `px`."""
    assert scene.intrinsics is not None and scene.pose is not None
    k = scene.intrinsics
    ray = np.array([(px[0] - k.cx) / k.fx, (px[1] - k.cy) / k.fy, 1.0])
    world_ray = scene.pose[:3, :3] @ ray
    table_depth = (table_height - scene.pose[2, 3]) / world_ray[2]
    return np.array([abs(table_depth) / k.fx, abs(table_depth) / k.fy])


class RadialPushPlanner:
    """Minimum-volume radial pushes for anomalous targets (paper.md section 6).

    Args:
        n_directions: Candidate push directions, evenly spaced from angle 0 (24: every pi/12).
        push_length: Length of each candidate push from the centroid, m.
        approach_offset: Height above the push start the arm approaches to, m.
        push_speed: Tip speed along the push, m/s.
        line_speed: Tip speed of the straight descent, m/s.
        clearance: Tip height above the table during the push, m; outside the push the
            tip stays at least this high.
        gripper_width: Width of the closed gripper across the push, m.
        footprint_radius: Radius of the gripper's footprint that must be in open space, m.
        open_space_depth_margin: Height above the table below which a pixel is open space, m.
        max_start_distance: Farthest the start may slide back from the centroid, m.
    """

    name = "radial-push"

    def __init__(
        self,
        *,
        n_directions: int = 24,
        push_length: float = 0.10,
        approach_offset: float = 0.10,
        push_speed: float = 0.05,
        line_speed: float = 0.10,
        clearance: float = 0.01,
        gripper_width: float = 0.02,
        footprint_radius: float = 0.015,
        open_space_depth_margin: float = 0.005,
        max_start_distance: float = 0.20,
    ) -> None:
        self.n_directions = n_directions
        self.push_length = push_length
        self.approach_offset = approach_offset
        self.push_speed = push_speed
        self.line_speed = line_speed
        self.clearance = clearance
        self.gripper_width = gripper_width
        self.footprint_radius = footprint_radius
        self.open_space_depth_margin = open_space_depth_margin
        self.max_start_distance = max_start_distance

    def envelope(self, cell: CellModel) -> SafetyEnvelope:
        """The safety envelope this planner's plans are checked against."""
        return SafetyEnvelope(cell, clearance=self.clearance, push_height=self.clearance)

    def plan(
        self,
        scene: Scene,
        scores: npt.ArrayLike | None,
        targets: Sequence[Target],
        cell: CellModel,
    ) -> list[PushPlan]:
        """Plan one push per target, in the targets' order.

        Args:
            scene: The scene with depth, intrinsics and pose (world_T_camera).
            scores: The detector's (H, W) anomaly map; the targets already carry its
                priorities, so it is only checked against the depth image's shape.
            targets: The targets to push (their centroids are the push origins).
            cell: The workcell model and its current state.

        Returns:
            One `PushPlan` per target; refused ones carry a status and reasons.

        Raises:
            ValueError: If the scene lacks depth, intrinsics or pose, `scores` does not match
                the depth image, or a parameter is out of range.
        """
        if self.n_directions < 1 or self.push_length <= 0.0 or self.gripper_width <= 0.0:
            raise ValueError("n_directions, push_length and gripper_width must be positive")
        heights = height_map(scene, cell.table_height)
        if scores is not None and np.shape(scores)[:2] != heights.shape:
            raise ValueError(f"scores {np.shape(scores)} do not match depth {heights.shape}")
        return [self._plan_target(scene, heights, target, cell) for target in targets]

    def _plan_target(
        self, scene: Scene, heights: FloatArray, target: Target, cell: CellModel
    ) -> PushPlan:
        centroid = (float(target.centroid[0]), float(target.centroid[1]))
        directions = np.arange(self.n_directions, dtype=np.float64) * (
            2.0 * math.pi / self.n_directions
        )
        gsd = _metres_per_pixel(scene, cell.table_height, centroid)
        # Metres per pixel along each direction and across it.
        along_m = np.hypot(np.cos(directions) * gsd[0], np.sin(directions) * gsd[1])
        across_m = np.hypot(np.sin(directions) * gsd[0], np.cos(directions) * gsd[1])
        volumes = swept_volumes(
            heights,
            centroid,
            directions,
            self.push_length / along_m,
            self.gripper_width / across_m,
            self.push_length,
            self.gripper_width,
        )

        base = PushPlan(
            target.label,
            PlanStatus.OUT_OF_IMAGE,
            ("every candidate push leaves the depth image",),
            centroid,
            math.nan,
            math.inf,
            directions,
            volumes,
        )
        if not np.isfinite(volumes).any():
            return base
        best = int(np.argmin(volumes))
        direction = float(directions[best])
        unit = np.array([math.cos(direction), math.sin(direction)])
        end_px = np.asarray(centroid) + unit * self.push_length / along_m[best]
        start_px = self._open_start(heights, centroid, unit, float(along_m[best]), gsd)
        base = replace(base, direction=direction, volume=float(volumes[best]))
        if start_px is None:
            reason = (
                f"no open space within {self.max_start_distance:.3f} m behind the target "
                f"along {math.degrees(direction):.0f} deg"
            )
            return replace(base, status=PlanStatus.NO_OPEN_SPACE, reasons=(reason,))
        base = replace(base, start_px=_pair(start_px), end_px=_pair(end_px))
        start_w = _back_project(scene, start_px)
        end_w = _back_project(scene, end_px)
        if start_w is None or end_w is None:
            return replace(base, reasons=("no valid depth at the push's start or end pixel",))
        push_z = cell.table_height + self.clearance
        start_w[2] = push_z
        end_w[2] = push_z
        status, reasons, rail, trajectory = self._trajectory(cell, start_w, end_w)
        plan = replace(
            base,
            status=status,
            reasons=reasons,
            start_world=start_w,
            end_world=end_w,
            rail_position=rail,
            trajectory=trajectory,
        )
        if trajectory is None:
            return plan
        verdict = check_plan(plan, self.envelope(cell))
        if verdict.ok:
            return plan
        return replace(plan, status=PlanStatus.UNSAFE, reasons=verdict.reasons, trajectory=None)

    def _open_start(
        self,
        heights: FloatArray,
        centroid: tuple[float, float],
        unit: FloatArray,
        along_m: float,
        gsd: FloatArray,
    ) -> FloatArray | None:
        """The first point behind the centroid (1 px steps) whose footprint is open space."""
        rows, cols = heights.shape
        steps = int(math.floor(self.max_start_distance / along_m))
        back = np.asarray(centroid)[None, :] - np.arange(steps + 1)[:, None] * unit[None, :]
        radius_px = self.footprint_radius / gsd
        extent = int(math.ceil(float(radius_px.max())))
        grid = np.mgrid[-extent : extent + 1, -extent : extent + 1].reshape(2, -1).T.astype(float)
        disc = grid[((grid[:, 0] / radius_px[0]) ** 2 + (grid[:, 1] / radius_px[1]) ** 2) <= 1.0]
        u = back[:, None, 0] + disc[None, :, 0]
        v = back[:, None, 1] + disc[None, :, 1]
        inside = np.all((u >= 0) & (u <= cols - 1) & (v >= 0) & (v <= rows - 1), axis=1)
        filled = np.nan_to_num(heights, nan=np.inf)
        h = ndimage.map_coordinates(filled, [v.ravel(), u.ravel()], order=0, mode="nearest")
        open_space = inside & (h.reshape(u.shape).max(axis=1) < self.open_space_depth_margin)
        if not open_space.any():
            return None
        return np.asarray(back[int(np.argmax(open_space))], dtype=float)

    def _trajectory(
        self, cell: CellModel, start_w: FloatArray, end_w: FloatArray
    ) -> tuple[PlanStatus, tuple[str, ...], float, Trajectory | None]:
        """Rail position, IK and the five segments; a status and reasons if any fails."""
        wanted = cell.rail_in_line_with(0.5 * (start_w + end_w))
        rail = float(np.clip(wanted, *cell.rail_limits))
        lift = np.array([0.0, 0.0, self.approach_offset])
        waypoints = {"approach": start_w + lift, "start": start_w, "end": end_w}
        waypoints["retract"] = end_w + lift
        seed = np.asarray(cell.current_joints, dtype=float)
        solved: dict[str, FloatArray] = {}
        for name, point in waypoints.items():
            result = cell.kinematics.inverse(cell.base_T_tool_for_tip(point, rail), seed)
            if not result.ok:
                where = "at the end of its travel" if rail != wanted else "in line"
                reason = (
                    f"{name} point {np.round(point, 3).tolist()} m is out of reach of the arm "
                    f"with the rail {where} at {rail:.3f} m (IK: {result.status.value})"
                )
                return PlanStatus.OUT_OF_REACH, (reason,), rail, None
            solved[name] = np.r_[rail, result.q]
            seed = result.q
        home = cell.current_state
        try:
            parts = [(Segment.APPROACH, *joint_move(cell, home, solved["approach"]))]
            descend = straight_line(cell, parts[-1][2][-1], start_w, self.line_speed)
            parts.append((Segment.DESCEND, *descend))
            push = straight_line(cell, descend[1][-1], end_w, self.push_speed)
            parts.append((Segment.PUSH, *push))
            parts.append((Segment.RETRACT, *joint_move(cell, push[1][-1], solved["retract"])))
            parts.append((Segment.RETURN, *joint_move(cell, solved["retract"], home)))
        except SegmentError as error:
            status = PlanStatus.OUT_OF_REACH if error.unreachable else PlanStatus.TRAJECTORY_FAILED
            return status, (error.reason,), rail, None
        return PlanStatus.OK, (), rail, concatenate(parts)


def _pair(point: FloatArray) -> tuple[float, float]:
    return (float(point[0]), float(point[1]))


def _back_project(scene: Scene, px: FloatArray) -> FloatArray | None:
    """World point of pixel `px` at its depth (median of the valid 3 x 3 neighbours)."""
    assert scene.depth is not None and scene.intrinsics is not None and scene.pose is not None
    k = scene.intrinsics
    rows, cols = scene.depth.shape
    col, row = int(round(float(px[0]))), int(round(float(px[1])))
    patch = np.asarray(
        scene.depth[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2], dtype=float
    )
    valid = patch[np.isfinite(patch) & (patch > 0.0)]
    if not (0 <= row < rows and 0 <= col < cols) or valid.size == 0:
        return None
    depth = float(np.median(valid))
    camera_point = depth * np.array(
        [(px[0] - k.cx) / k.fx, (px[1] - k.cy) / k.fy, 1.0, 1.0 / depth]
    )
    return np.asarray((scene.pose @ camera_point)[:3], dtype=float)
