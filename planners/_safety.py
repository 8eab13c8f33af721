"""`check_plan`: an independent safety check of a planned push before anything executes it.

The check recomputes the tip and every joint frame from the sampled joints with its own DH
product (`dh_frames`), not with the kinematics the planner used, and checks the workspace box,
the table clearance (lower only in the push segment, down to the push height), joint positions
and joint speeds (finite differences of the samples) and that no joint frame is below the
table. It returns every reason a plan fails, not just the first.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from ._kinematics import CellModel, FloatArray, dh_frames
from ._trajectory import Segment

if TYPE_CHECKING:
    from ._radial import PushPlan

__all__ = ["Box", "SafetyEnvelope", "SafetyVerdict", "check_path", "check_plan", "joint_path"]

Box = tuple[tuple[float, float, float], tuple[float, float, float]]
"""An axis-aligned world box, (lower corner, upper corner), m."""

POSITION_TOLERANCE = 1e-4
"""Slack on heights and the workspace box, m (well below the 1 mm line sampling)."""
_JOINTS = ("rail", "q1", "q2", "q3", "q4", "q5", "q6")
SPEED_TOLERANCE = 1e-6
"""Relative slack on joint speed limits (floating point only)."""


@dataclass(frozen=True, eq=False)
class SafetyEnvelope:
    """What every motion of the cell keeps to: a planned push, and every move the cycle sends.

    Attributes:
        cell: The workcell: rail and base frames, tip, table, limits and workspace box.
        clearance: Least tip height above the table outside the push segment, m.
        push_height: Least tip height above the table in the push segment, m.
        link_clearance: Least height of every joint frame above the table, m.
        keep_out: World boxes no joint frame and no tip may enter (the rail, camera mounts).
        max_joint_speed: Fastest leading-joint speed a joint move may be sent at, rad/s
            (ur_rtde's moveJ default).
        max_tool_speed: Fastest tool speed of a straight move, m/s (ur_rtde's moveL default).
        max_rail_speed: Fastest rail move, m/s.
        position_tolerance: Slack on heights and the box, m.
    """

    cell: CellModel
    clearance: float = 0.01
    push_height: float = 0.01
    link_clearance: float = 0.0
    keep_out: tuple[Box, ...] = ()
    max_joint_speed: float = 1.05
    max_tool_speed: float = 0.25
    max_rail_speed: float = 0.1
    position_tolerance: float = POSITION_TOLERANCE


@dataclass(frozen=True)
class SafetyVerdict:
    """The outcome of `check_plan`.

    Attributes:
        ok: Whether the plan may run.
        reasons: Why not, one line per violated rule (empty when ok).
    """

    ok: bool
    reasons: tuple[str, ...]


def _tip_and_links(envelope: SafetyEnvelope, joints: FloatArray) -> tuple[FloatArray, FloatArray]:
    """World tip positions (K, 3) and joint frame origins (K, 7, 3) of sampled joints."""
    cell = envelope.cell
    frames = dh_frames(joints[:, 1:])
    world_R_base = cell.world_R_base
    base_at = np.asarray(cell.base_origin) + joints[:, :1] * np.asarray(cell.rail_axis)
    links = np.einsum("ij,kmj->kmi", world_R_base, frames[:, :, :3, 3]) + base_at[:, None, :]
    flange = frames[:, -1]
    tip_in_base = flange[:, :3, 3] + np.einsum("kij,j->ki", flange[:, :3, :3], cell.tip_offset)
    tip = tip_in_base @ world_R_base.T + base_at
    return tip, links


def check_plan(plan: PushPlan, envelope: SafetyEnvelope) -> SafetyVerdict:
    """Check a plan's sampled trajectory against the safety envelope.

    Args:
        plan: A `PushPlan` with a trajectory.
        envelope: The limits to keep to.

    Returns:
        A `SafetyVerdict`; a plan without a trajectory is not ok.
    """
    trajectory = plan.trajectory
    if trajectory is None or trajectory.times.size == 0:
        return SafetyVerdict(False, ("the plan has no trajectory",))
    cell = envelope.cell
    times, joints = trajectory.times, trajectory.joints
    if joints.ndim != 2 or joints.shape != (times.size, 7) or not np.all(np.isfinite(joints)):
        return SafetyVerdict(False, ("the trajectory is not a finite (K, 7) joint array",))
    if times.size > 1 and not np.all(np.diff(times) > 0.0):
        return SafetyVerdict(False, ("the trajectory's times do not strictly increase",))

    tip, links = _tip_and_links(envelope, joints)
    where = [
        f"t = {t:.3f} s ({segment})" for t, segment in zip(times, trajectory.segments, strict=True)
    ]
    # Only the push itself may go down to the push height.
    floor = np.where(trajectory.mask(Segment.PUSH), envelope.push_height, envelope.clearance)
    reasons = _pose_reasons(envelope, joints, tip, links, where, floor, "allowed")
    straight = trajectory.mask(Segment.DESCEND) | trajectory.mask(Segment.PUSH)
    if times.size > 1 and straight[1:].any():
        # Straight segments are sent as moveL at their peak tip speed: it must be allowed.
        tip_speed = np.linalg.norm(np.diff(tip, axis=0), axis=1) / np.diff(times)
        fast_tip = straight[1:] & (tip_speed > envelope.max_tool_speed * (1.0 + SPEED_TOLERANCE))
        if fast_tip.any():
            k = int(np.argmax(fast_tip)) + 1
            reasons.append(
                f"tool speed {tip_speed[k - 1]:.3f} m/s over the {envelope.max_tool_speed:.3f} "
                f"m/s allowed at t = {times[k]:.3f} s ({trajectory.segments[k]})"
            )
    if times.size > 1:
        speed = np.abs(np.diff(joints, axis=0)) / np.diff(times)[:, None]
        fast = speed > cell.speed_limits * (1.0 + SPEED_TOLERANCE)
        if fast.any():
            k, j = (int(i) for i in np.unravel_index(int(np.argmax(fast)), fast.shape))
            reasons.append(
                f"joint {_JOINTS[j]} at {speed[k, j]:.3f}/s over its "
                f"{cell.speed_limits[j]:.3f}/s limit at t = {times[k]:.3f} s "
                f"({trajectory.segments[k]})"
            )
    return SafetyVerdict(not reasons, tuple(reasons))


def joint_path(start: npt.ArrayLike, end: npt.ArrayLike, *, step: float = 0.01) -> FloatArray:
    """Samples of the straight joint-space move from `start` to `end`, ends included.

    A joint move (moveJ) interpolates every joint linearly in time between its ends, so the
    tip and links sweep the poses of these samples; `step` bounds the largest joint change
    between neighbours (rad, or m for the rail).
    """
    a, b = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
    n = max(1, int(np.ceil(float(np.abs(b - a).max(initial=0.0)) / step)))
    samples: FloatArray = a + (b - a) * np.linspace(0.0, 1.0, n + 1)[:, None]
    return samples


def check_path(envelope: SafetyEnvelope, joints: npt.ArrayLike) -> SafetyVerdict:
    """Check the poses of a sampled motion (rail and six joints per row) against the envelope.

    Every sample is checked: the tip inside the workspace box and at least `clearance` above
    the table, every joint frame at least `link_clearance` above it, no tip or joint frame in
    a keep-out box, the rail and joints within their limits. Speeds are the caller's to check
    (a commanded move has one speed, not sampled times).

    Returns:
        A `SafetyVerdict` naming each rule broken, with the first sample that breaks it.
    """
    path = np.atleast_2d(np.asarray(joints, dtype=float))
    if path.ndim != 2 or path.shape[1] != 7 or not np.all(np.isfinite(path)):
        return SafetyVerdict(False, ("the motion is not a finite (K, 7) joint array",))
    tip, links = _tip_and_links(envelope, path)
    where = [f"sample {k} of {len(path)}" for k in range(len(path))]
    floor = np.full(len(path), envelope.clearance)
    reasons = _pose_reasons(envelope, path, tip, links, where, floor, "clearance")
    return SafetyVerdict(not reasons, tuple(reasons))


def _pose_reasons(
    envelope: SafetyEnvelope,
    joints: FloatArray,
    tip: FloatArray,
    links: FloatArray,
    where: list[str],
    floor: FloatArray,
    floor_name: str,
) -> list[str]:
    """The rules on every sampled pose, each with the first sample that breaks it.

    The tip inside the workspace box and above `floor` (per sample, m above the table), every
    joint frame above the table, no tip or frame in a keep-out box, rail and joints within
    their limits.
    """
    cell = envelope.cell
    tol = envelope.position_tolerance
    reasons = []
    low, high = np.asarray(cell.workspace_min) - tol, np.asarray(cell.workspace_max) + tol
    outside = np.any((tip < low) | (tip > high), axis=1)
    if outside.any():
        k = int(np.argmax(outside))
        reasons.append(
            f"tip leaves the workspace box at {where[k]}: tip at {np.round(tip[k], 4).tolist()} m"
        )
    height = tip[:, 2] - cell.table_height
    low_tip = height < floor - tol
    if low_tip.any():
        k = int(np.argmax(low_tip))
        reasons.append(
            f"tip {1000 * height[k]:.1f} mm above the table at {where[k]}, below the "
            f"{1000 * floor[k]:.1f} mm {floor_name}"
        )
    link_height = links[:, :, 2] - cell.table_height
    low_link = link_height < envelope.link_clearance - tol
    if low_link.any():
        k, frame = (int(i) for i in np.unravel_index(int(np.argmax(low_link)), low_link.shape))
        reasons.append(
            f"joint frame {frame} {1000 * link_height[k, frame]:.1f} mm above the table at "
            f"{where[k]}, below the table clearance"
        )
    reasons.extend(_keep_out_reasons(envelope, tip, links, where))
    beyond = (joints < cell.lower_limits - 1e-9) | (joints > cell.upper_limits + 1e-9)
    if beyond.any():
        k, j = (int(i) for i in np.unravel_index(int(np.argmax(beyond)), beyond.shape))
        reasons.append(f"joint {_JOINTS[j]} at {joints[k, j]:.4f} beyond its limits at {where[k]}")
    return reasons


def _keep_out_reasons(
    envelope: SafetyEnvelope, tip: FloatArray, links: FloatArray, where: list[str]
) -> list[str]:
    reasons = []
    points = np.concatenate([tip[:, None, :], links], axis=1)  # (K, 8, 3): tip, then frames
    for index, (lower, upper) in enumerate(envelope.keep_out):
        inside = np.all((points > np.asarray(lower)) & (points < np.asarray(upper)), axis=2)
        if inside.any():
            k, point = (int(i) for i in np.unravel_index(int(np.argmax(inside)), inside.shape))
            what = "tip" if point == 0 else f"joint frame {point - 1}"
            reasons.append(
                f"{what} enters keep-out box {index} {[list(lower), list(upper)]} at {where[k]}"
            )
    return reasons
