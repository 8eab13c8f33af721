"""Trajectories for the planner: ruckig joint-space moves and time-scaled straight lines.

Joint-space moves go state to state in one ruckig call (rest to rest, never with ruckig's
intermediate waypoints, which its PyPI build sends to a cloud service). A straight Cartesian
line is sampled every `LINE_STEP`, each sample solved by IK warm-started from the previous one,
and timed by a one-dimensional ruckig profile on path length whose speed keeps every joint
within its limit; the joints between line samples are interpolated linearly in path length.
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from ruckig import InputParameter, Result, Ruckig
from ruckig import Trajectory as RuckigTrajectory

from ._kinematics import CellModel, dh_frames

__all__ = [
    "LINE_STEP",
    "SPEED_MARGIN",
    "Segment",
    "SegmentError",
    "Trajectory",
    "concatenate",
    "joint_move",
    "straight_line",
]

FloatArray = npt.NDArray[np.float64]

LINE_STEP = 0.001
"""Spacing of IK samples along a straight line, m."""
LINE_IK_TOLERANCE = 1e-9
"""Largest flange position (m) and rotation-matrix error a closed-form line sample may have."""
SPEED_MARGIN = 0.95
"""Fraction of each speed limit a planned trajectory may use (room for sampling)."""


class Segment(enum.Enum):
    """The parts of a push, in execution order."""

    APPROACH = "approach"
    """Joint-space move (rail included) to `approach_offset` above the push start."""
    DESCEND = "descend"
    """Straight line down to the push height."""
    PUSH = "push"
    """Straight line through the target at the push height."""
    RETRACT = "retract"
    """Straight line up by `approach_offset`."""
    RETURN = "return"
    """Joint-space move back to where the plan started."""


class SegmentError(RuntimeError):
    """A segment could not be planned; `reason` says why (IK or ruckig)."""

    def __init__(self, reason: str, *, unreachable: bool) -> None:
        """Store the reason and whether it is a reach failure."""
        super().__init__(reason)
        self.reason = reason
        self.unreachable = unreachable


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A sampled joint trajectory.

    Attributes:
        times: (K,) sample times from the plan's start, s, strictly increasing.
        joints: (K, 7) joint vectors (rail m, q1..q6 rad) at those times.
        segments: (K,) `Segment` value of each sample (a boundary sample belongs to the earlier
            segment).
    """

    times: FloatArray
    joints: FloatArray
    segments: tuple[str, ...]

    @property
    def duration(self) -> float:
        """Time of the last sample, s."""
        return float(self.times[-1]) if self.times.size else 0.0

    def mask(self, segment: Segment) -> npt.NDArray[np.bool_]:
        """Which samples belong to `segment`, (K,)."""
        return np.array([s == segment.value for s in self.segments], dtype=bool)


def _sample(profile: RuckigTrajectory, period: float) -> tuple[FloatArray, FloatArray]:
    """Times 0, period, ..., duration (the end included) and positions of a ruckig profile."""
    duration = float(profile.duration)
    if duration <= 0.0:
        return np.zeros(1), np.array([profile.at_time(0.0)[0]], dtype=float)
    count = max(int(math.ceil(duration / period - 1e-9)), 1)
    times = np.minimum(np.arange(count + 1) * period, duration)
    positions = np.array([profile.at_time(float(t))[0] for t in times], dtype=float)
    return times, positions


def _rest_to_rest(
    start: FloatArray,
    goal: FloatArray,
    velocity: FloatArray,
    acceleration: FloatArray,
    jerk: FloatArray,
) -> RuckigTrajectory:
    """One state-to-state ruckig profile (no intermediate waypoints)."""
    dofs = int(start.size)
    parameters = InputParameter(dofs)
    parameters.current_position = start.tolist()
    parameters.current_velocity = [0.0] * dofs
    parameters.current_acceleration = [0.0] * dofs
    parameters.target_position = goal.tolist()
    parameters.target_velocity = [0.0] * dofs
    parameters.target_acceleration = [0.0] * dofs
    parameters.max_velocity = velocity.tolist()
    parameters.max_acceleration = acceleration.tolist()
    parameters.max_jerk = jerk.tolist()
    profile = RuckigTrajectory(dofs)
    result = Ruckig(dofs).calculate(parameters, profile)
    if result not in (Result.Working, Result.Finished):
        raise SegmentError(f"ruckig failed ({result})", unreachable=False)
    return profile


def joint_move(
    cell: CellModel, start: FloatArray, goal: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """A rest-to-rest joint-space move of (rail, q1..q6) within the cell's limits.

    Args:
        cell: Limits and the control period.
        start: (7,) joint vector at the start.
        goal: (7,) joint vector at the end.

    Returns:
        `(times, joints)`: (K,) from 0 and (K, 7).

    Raises:
        SegmentError: If ruckig finds no profile.
    """
    velocity = cell.speed_limits * SPEED_MARGIN
    acceleration = np.full(7, cell.joint_acceleration_limit)
    acceleration[0] = cell.rail_acceleration_limit
    jerk = np.full(7, cell.joint_jerk_limit)
    jerk[0] = 10.0 * cell.rail_acceleration_limit
    profile = _rest_to_rest(start, goal, velocity, acceleration, jerk)
    return _sample(profile, cell.control_period)


def straight_line(
    cell: CellModel,
    start: FloatArray,
    world_end: FloatArray,
    speed: float,
) -> tuple[FloatArray, FloatArray]:
    """The tip along a straight world line from where `start` puts it, rail fixed.

    Args:
        cell: Kinematics, limits and the control period.
        start: (7,) joint vector at the start (rail, q1..q6); the rail stays there.
        world_end: (3,) world tip position at the end, m.
        speed: Largest tip speed along the line, m/s.

    Returns:
        `(times, joints)`: (K,) from 0 and (K, 7).

    Raises:
        SegmentError: If a line sample has no IK solution or ruckig finds no profile.
    """
    rail = float(start[0])
    world_start = cell.world_tip(start)
    length = float(np.linalg.norm(world_end - world_start))
    count = max(int(math.ceil(length / LINE_STEP)), 1)
    fractions = np.linspace(0.0, 1.0, count + 1)
    arclength = fractions * length
    points = world_start + fractions[:, None] * (world_end - world_start)
    arm = _solve_line(cell, rail, points, np.asarray(start[1:], dtype=float), arclength)
    # The path speed that keeps every joint within its limit on every 1 mm piece.
    slopes = np.abs(np.diff(arm, axis=0)) / np.maximum(np.diff(arclength)[:, None], 1e-12)
    limits = np.asarray(cell.joint_speed_limits) * SPEED_MARGIN
    worst = float((slopes / limits).max()) if count else 0.0
    path_speed = min(speed, 1.0 / worst) if worst > 0.0 else speed
    profile = _rest_to_rest(
        np.zeros(1),
        np.array([length]),
        np.array([path_speed]),
        np.array([cell.cartesian_acceleration_limit]),
        np.array([cell.cartesian_jerk_limit]),
    )
    times, s = _sample(profile, cell.control_period)
    s = np.clip(s[:, 0], 0.0, length)
    joints = np.empty((times.size, 7))
    joints[:, 0] = rail
    for j in range(6):
        joints[:, j + 1] = np.interp(s, arclength, arm[:, j])
    return times, joints


@functools.cache
def _closed_form() -> Any:
    """The `ur-analytic-ik` UR3e module, or None when it is not installed."""
    try:
        from ur_analytic_ik import ur3e
    except ImportError:
        return None
    return ur3e


def _wrap(angles: FloatArray) -> FloatArray:
    """Angles wrapped into [-pi, pi)."""
    return np.asarray((angles + math.pi) % (2 * math.pi) - math.pi, dtype=float)


def _solve_line(
    cell: CellModel, rail: float, points: FloatArray, q_start: FloatArray, arclength: FloatArray
) -> FloatArray:
    """Arm joints (K, 6) putting the tip, pointing down, at each world point, in order.

    Each point starts from the previous point's joints: with `ur-analytic-ik` installed, its
    closed-form branch nearest them (about 60 us a point), unwrapped to the nearest
    equivalent angles and accepted only if the DH forward kinematics reproduce the pose to
    `LINE_IK_TOLERANCE`; otherwise, or failing that check, the injected IK warm-started there.

    Raises:
        SegmentError: If a point has no solution.
    """
    base_T_world = np.linalg.inv(cell.world_T_base(rail))
    base_R_tool = np.asarray(cell.base_R_tool_down, dtype=float)
    targets = np.tile(np.eye(4), (points.shape[0], 1, 1))
    targets[:, :3, :3] = base_R_tool
    tip_in_base = points @ base_T_world[:3, :3].T + base_T_world[:3, 3]
    targets[:, :3, 3] = tip_in_base - base_R_tool @ np.asarray(cell.tip_offset)
    closed_form = _closed_form()
    arm = np.empty((points.shape[0], 6))
    arm[0] = q_start
    from_closed_form = np.zeros(points.shape[0], dtype=bool)
    for k in range(1, points.shape[0]):
        previous = arm[k - 1]
        branches = (
            []
            if closed_form is None
            else closed_form.inverse_kinematics_closest(targets[k], *previous)
        )
        if branches:
            arm[k] = previous + _wrap(np.asarray(branches[0], dtype=float) - previous)
            from_closed_form[k] = True
        else:
            arm[k] = _injected_ik(cell, targets[k], previous, arclength[k])
    # Check the closed-form samples with the DH forward kinematics; re-solve any that fail.
    flanges = dh_frames(arm)[:, -1]
    position_error = np.linalg.norm(flanges[:, :3, 3] - targets[:, :3, 3], axis=1)
    rotation_error = np.linalg.norm(flanges[:, :3, :3] - targets[:, :3, :3], axis=(1, 2))
    bad = from_closed_form & (
        (position_error > LINE_IK_TOLERANCE) | (rotation_error > LINE_IK_TOLERANCE)
    )
    for k in np.flatnonzero(bad).tolist():
        arm[k] = _injected_ik(cell, targets[k], arm[k - 1], arclength[k])
    return arm


def _injected_ik(
    cell: CellModel, base_T_tool: FloatArray, seed: FloatArray, distance: float
) -> FloatArray:
    """The injected IK warm-started at `seed`, then with its own seeding; raises on failure."""
    result = cell.kinematics.inverse(base_T_tool, seed, use_analytic=False)
    if not result.ok:
        result = cell.kinematics.inverse(base_T_tool, seed, use_analytic=True)
    if not result.ok:
        raise SegmentError(
            f"no IK solution {1000 * distance:.0f} mm along the line ({result.status.value})",
            unreachable=True,
        )
    return np.asarray(result.q, dtype=float)


def concatenate(parts: list[tuple[Segment, FloatArray, FloatArray]]) -> Trajectory:
    """Join segments end to start into one `Trajectory`.

    Each segment after the first loses its first sample, which repeats the previous one's last.
    """
    times: list[FloatArray] = []
    joints: list[FloatArray] = []
    labels: list[str] = []
    offset = 0.0
    for index, (segment, t, q) in enumerate(parts):
        keep = slice(0, None) if index == 0 else slice(1, None)
        times.append(t[keep] + offset)
        joints.append(q[keep])
        labels.extend([segment.value] * int(t[keep].size))
        offset += float(t[-1])
    return Trajectory(np.concatenate(times), np.concatenate(joints), tuple(labels))
