"""`clutterscope plan`: push plans for a scored scene, checked by the safety envelope.

The planner is a plugin; the safety check is not: every plan is checked here with
`check_plan` against the cell's envelope before it is reported as executable, whatever the
planner claims (docs/architecture.md, "Contracts": safety checks run in the orchestrator,
never in a plugin).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from clutterscope.core import HOME_JOINTS, RAIL_TRAVEL, CellGeometry
from clutterscope.detectors import SceneError, load_scene, prioritise
from clutterscope.planners import (
    ArmKinematics,
    CellModel,
    PushPlan,
    SafetyEnvelope,
    Trajectory,
    check_plan,
)
from clutterscope.plugins import PluginError, PluginRegistry

from ..common import UserError
from ._detect import staged_output

__all__ = [
    "TRAJECTORIES_NAME",
    "PlanResult",
    "cell_model_for",
    "load_trajectories",
    "plan_detected",
    "plan_scene",
    "simulated_cell_model",
]


def simulated_cell_model() -> CellModel:
    """The planner's model of the simulated cell (core's `CellGeometry`), arm at ToF home."""
    from clutterscope.drivers import Ur3eKinematics

    geometry = CellGeometry()
    kinematics = Ur3eKinematics()
    home_rail, home_pose = geometry.tof_home()
    home = kinematics.inverse(home_pose, HOME_JOINTS)
    if not home.ok:
        raise RuntimeError(f"the simulated cell's home pose has no IK solution: {home.status}")
    return cell_model_for(
        geometry, joints=home.q, rail=home_rail, rail_limits=RAIL_TRAVEL, kinematics=kinematics
    )


@dataclass(frozen=True)
class PlanResult:
    """Plans for one scored scene, each with the orchestrator's own safety verdict."""

    planner: str
    scene: Path
    plans: list[PushPlan]
    verdicts: list[tuple[bool, tuple[str, ...]]]
    seconds: float
    out_dir: Path | None

    def to_dict(self) -> dict[str, Any]:
        """The JSON object `clutterscope plan --json` prints."""
        return {
            "planner": self.planner,
            "scene": str(self.scene),
            "seconds": round(self.seconds, 6),
            "plans": [
                _plan_dict(plan, ok, reasons)
                for plan, (ok, reasons) in zip(self.plans, self.verdicts, strict=True)
            ],
            "out": str(self.out_dir) if self.out_dir else None,
        }


def plan_scene(
    registry: PluginRegistry,
    detect_dir: Path,
    *,
    planner: str = "radial-push",
    targets: int = 3,
    out_dir: Path | None = None,
    cell: CellModel | None = None,
) -> PlanResult:
    """Plan pushes for the top targets of a scene `clutterscope detect --out` scored.

    Args:
        registry: Where the planner is looked up.
        detect_dir: The folder detect wrote (result.json names the scene; scores.npy and
            superpixels.npy beside it).
        planner: Planner name.
        targets: How many targets (top-k superpixels by priority).
        out_dir: Where to write plans.json and plans.png; None writes nothing.
        cell: The workcell model; the simulated cell's by default.
    """
    return plan_detected(
        registry,
        detect_dir,
        cell=cell or simulated_cell_model(),
        planner=planner,
        targets=targets,
        out_dir=out_dir,
    )


def _plan_dict(plan: PushPlan, safe: bool, reasons: tuple[str, ...]) -> dict[str, Any]:
    def point(value: Any) -> list[float] | None:
        return None if value is None else [round(float(v), 6) for v in value]

    trajectory = plan.trajectory
    segments: dict[str, float] = {}
    if trajectory is not None:
        for name in dict.fromkeys(trajectory.segments):
            times = trajectory.times[np.asarray(trajectory.segments) == name]
            segments[name] = round(float(times.max() - times.min()), 4)
    return {
        "target": plan.label,
        "status": plan.status.value,
        "safe": safe,
        "reasons": list(reasons),
        "centroid_px": point(plan.centroid_px),
        "direction_deg": None
        if np.isnan(plan.direction)
        else round(float(np.degrees(plan.direction)), 2),
        "volume_m3": None if not np.isfinite(plan.volume) else float(plan.volume),
        "start_px": point(plan.start_px),
        "end_px": point(plan.end_px),
        "start_world_m": point(plan.start_world),
        "end_world_m": point(plan.end_world),
        "rail_position_m": None if np.isnan(plan.rail_position) else round(plan.rail_position, 4),
        "duration_s": None if trajectory is None else round(trajectory.duration, 3),
        "segment_durations_s": segments,
        # Every ray the planner weighed, for the report's figure; JSON has no inf, so a push
        # that leaves the image has volume null.
        "candidate_directions_deg": [
            round(float(np.degrees(a)), 2) for a in np.asarray(plan.candidate_directions)
        ],
        "candidate_volumes_m3": [
            float(v) if np.isfinite(v) else None for v in np.asarray(plan.candidate_volumes)
        ],
    }


# --- the cycle's planning (orchestrator/cycle/_stages.py) ---------------------------------------

TRAJECTORIES_NAME = "trajectories.npz"
"""File beside plans.json holding each planned push's sampled trajectory."""


def cell_model_for(
    geometry: CellGeometry,
    *,
    joints: npt.ArrayLike,
    rail: float,
    rail_limits: tuple[float, float],
    kinematics: ArmKinematics | None = None,
) -> CellModel:
    """The planner's model of a cell with the arm and rail where they are now.

    Like `simulated_cell_model`, from the cell's calibration (`CellGeometry`), but with the
    current state: a plan starts from, and returns to, `joints` and `rail`.

    Args:
        geometry: The cell's transforms.
        joints: The arm's joints now, (6,) rad.
        rail: The rail position now, m.
        rail_limits: The rail's soft limits (low, high), m (the rail driver's `limits`).
        kinematics: The arm's kinematics; the UR3e's by default.
    """
    from clutterscope.drivers import Ur3eKinematics

    q = np.asarray(joints, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise ValueError(f"joints must be six finite angles, got {q.tolist()}")
    return CellModel(
        kinematics=kinematics if kinematics is not None else Ur3eKinematics(),
        base_origin=geometry.base_origin,
        base_yaw=geometry.base_yaw,
        rail_axis=geometry.rail_axis,
        rail_limits=(float(rail_limits[0]), float(rail_limits[1])),
        tip_offset=tuple(float(v) for v in geometry.tool_T_tip[:3, 3]),  # type: ignore[arg-type]
        base_R_tool_down=geometry.tool_down,
        table_height=geometry.mat_top,
        workspace_min=geometry.workspace_min,
        workspace_max=geometry.workspace_max,
        current_joints=tuple(float(v) for v in q),  # type: ignore[arg-type]
        current_rail=float(rail),
    )


def plan_detected(
    registry: PluginRegistry,
    detect_dir: Path,
    *,
    cell: CellModel,
    planner: str = "radial-push",
    params: dict[str, Any] | None = None,
    targets: int = 3,
    out_dir: Path | None = None,
) -> PlanResult:
    """`plan_scene` with planner parameters, for a cell in its current state.

    Every plan is checked here with `check_plan` against `SafetyEnvelope(cell)`, whatever the
    planner says. With `out_dir`, writes plans.json and plans.png as `plan_scene` does, and
    `TRAJECTORIES_NAME` with the trajectory of every plan that has one (read it back with
    `load_trajectories`).

    Raises:
        UserError: Unknown planner, parameters it rejects, or a detect folder or scene that
            cannot be read or has no depth, intrinsics and pose.
    """
    try:
        planner_class = registry.planner(planner)
    except PluginError as exc:
        raise UserError(str(exc)) from exc
    try:
        instance = planner_class(**dict(params or {}))
    except (TypeError, ValueError) as exc:
        raise UserError(f"planner {planner!r} rejected its parameters: {exc}") from exc
    try:
        result = json.loads((detect_dir / "result.json").read_text())
        scene_path = Path(result["scene"])
        scores = np.load(detect_dir / "scores.npy")
        labels = np.load(detect_dir / "superpixels.npy")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(
            f"{detect_dir}: not a folder `clutterscope detect --out` wrote ({exc})"
        ) from exc
    try:
        scene = load_scene(scene_path).scene
    except SceneError as exc:
        raise UserError(str(exc)) from exc
    if scene.depth is None or scene.intrinsics is None or scene.pose is None:
        raise UserError(
            f"{scene_path}: planning needs depth, intrinsics and pose (a registered scene)"
        )
    if scores.shape != scene.shape[:2] or labels.shape != scene.shape[:2]:
        raise UserError(f"{detect_dir}: scores {scores.shape} do not fit scene {scene.shape[:2]}")
    chosen = prioritise(scores, labels.astype(np.int32), scene.valid, k=targets).targets
    started = time.perf_counter()
    plans = list(instance.plan(scene, scores, chosen, cell))
    seconds = time.perf_counter() - started
    envelope = SafetyEnvelope(cell)
    verdicts: list[tuple[bool, tuple[str, ...]]] = []
    for plan in plans:
        if not plan.ok:
            verdicts.append((False, tuple(plan.reasons)))
            continue
        verdict = check_plan(plan, envelope)
        verdicts.append((verdict.ok, tuple(verdict.reasons)))
    outcome = PlanResult(planner, scene_path, plans, verdicts, seconds, out_dir)
    if out_dir is not None:
        from ._figures import save_plans

        with staged_output(out_dir) as stage:
            (stage / "plans.json").write_text(json.dumps(outcome.to_dict(), indent=2) + "\n")
            rgb = scene.rgb if scene.rgb is not None else np.zeros((*scene.shape[:2], 3), np.uint8)
            save_plans(plans, rgb, stage / "plans.png")
            arrays: dict[str, npt.NDArray[Any]] = {}
            for index, plan in enumerate(plans):
                if plan.trajectory is not None:
                    arrays[f"plan_{index}_times"] = plan.trajectory.times
                    arrays[f"plan_{index}_joints"] = plan.trajectory.joints
                    arrays[f"plan_{index}_segments"] = np.asarray(plan.trajectory.segments)
            np.savez(stage / TRAJECTORIES_NAME, **arrays)  # type: ignore[arg-type]
    return outcome


def load_trajectories(plan_dir: Path) -> dict[int, Trajectory]:
    """The trajectories `plan_detected` wrote, by plan index (plans without one are absent).

    Raises:
        UserError: If the file is missing or malformed.
    """
    path = plan_dir / TRAJECTORIES_NAME
    try:
        with np.load(path, allow_pickle=False) as data:
            indices = sorted(int(key.split("_")[1]) for key in data.files if key.endswith("_times"))
            return {
                index: Trajectory(
                    times=np.asarray(data[f"plan_{index}_times"], dtype=np.float64),
                    joints=np.asarray(data[f"plan_{index}_joints"], dtype=np.float64),
                    segments=tuple(str(s) for s in data[f"plan_{index}_segments"]),
                )
                for index in indices
            }
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"{path}: no readable push trajectories ({exc})") from exc
