"""`clutterscope plan`: push plans for a scored scene, checked by the safety envelope.

The planner is a plugin; the safety check is not: every plan is checked here with
`check_plan` against the cell's envelope before it is reported as executable, whatever the
planner claims (ARCHITECTURE.md: safety checks run in the orchestrator, never in a plugin).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clutterscope.detectors import SceneError, load_scene, prioritise
from clutterscope.planners import CellModel, PushPlan, SafetyEnvelope, check_plan
from clutterscope.plugins import PluginError, PluginRegistry

from ._errors import UserError
from ._offline import staged_output

__all__ = ["PlanResult", "plan_scene", "simulated_cell_model"]

# The workspace box of the simulated cell, world frame, m: the table in front of the rail.
_WORKSPACE_MIN = (-0.2, -0.8, 0.0)
_WORKSPACE_MAX = (0.8, 0.8, 1.2)


def simulated_cell_model() -> CellModel:
    """The planner's model of the simulated cell (drivers' `CellGeometry`), arm at ToF home."""
    from clutterscope.drivers import RAIL_TRAVEL, Ur3eKinematics
    from clutterscope.drivers.mock import HOME_JOINTS, CellGeometry

    geometry = CellGeometry()
    kinematics = Ur3eKinematics()
    home_rail, home_pose = geometry.tof_home()
    home = kinematics.inverse(home_pose, HOME_JOINTS)
    if not home.ok:
        raise RuntimeError(f"the simulated cell's home pose has no IK solution: {home.status}")
    return CellModel(
        kinematics=kinematics,
        base_origin=(
            geometry.base_x,
            -geometry.rail_direction * geometry.rail_centre,
            geometry.base_height,
        ),
        base_yaw=geometry.base_yaw,
        rail_axis=(0.0, geometry.rail_direction, 0.0),
        rail_limits=RAIL_TRAVEL,
        tip_offset=tuple(float(v) for v in geometry.tool_T_tip[:3, 3]),  # type: ignore[arg-type]
        base_R_tool_down=geometry.tool_down,  # type: ignore[arg-type]
        table_height=geometry.mat_top,
        workspace_min=(_WORKSPACE_MIN[0], _WORKSPACE_MIN[1], geometry.mat_top),
        workspace_max=_WORKSPACE_MAX,
        current_joints=tuple(float(v) for v in home.q),  # type: ignore[arg-type]
        current_rail=home_rail,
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
    try:
        planner_class = registry.planner(planner)
    except PluginError as exc:
        raise UserError(str(exc)) from exc
    result_file = detect_dir / "result.json"
    try:
        result = json.loads(result_file.read_text())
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
    model = cell or simulated_cell_model()
    started = time.perf_counter()
    plans = planner_class().plan(scene, scores, chosen, model)
    seconds = time.perf_counter() - started
    envelope = SafetyEnvelope(model)
    verdicts = []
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
    return outcome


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
    }
