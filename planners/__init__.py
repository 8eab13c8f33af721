"""clutterscope.planners: push planning for the workcell (the paper's section 6).

Pure and deterministic: a frozen `CellModel` (the injected UR3e kinematics, the rail, limits and
state), the scene and the targets in; `PushPlan`s with a status, and a sampled trajectory when
planned, out. `check_plan` independently checks a plan against a `SafetyEnvelope`.
"""

from ._kinematics import ArmKinematics, CellModel, IkSolution, dh_frames
from ._protocol import Planner
from ._radial import PlanStatus, PushPlan, RadialPushPlanner, height_map, swept_volumes
from ._safety import Box, SafetyEnvelope, SafetyVerdict, check_path, check_plan, joint_path
from ._trajectory import LINE_STEP, Segment, Trajectory

__all__ = [
    "LINE_STEP",
    "ArmKinematics",
    "Box",
    "CellModel",
    "IkSolution",
    "PlanStatus",
    "Planner",
    "PushPlan",
    "RadialPushPlanner",
    "SafetyEnvelope",
    "SafetyVerdict",
    "Segment",
    "Trajectory",
    "check_path",
    "check_plan",
    "dh_frames",
    "height_map",
    "joint_path",
    "swept_volumes",
]
