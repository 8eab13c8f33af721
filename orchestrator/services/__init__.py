"""Stage services: registration, detection and planning.

Typed in-memory functions that the offline CLI commands and the cycle both call, the
on-disk records they write and read, and their figures.
"""

from ._detect import (
    detect,
    evaluate,
    parse_params,
    staged_output,
)
from ._figures import (
    pyplot,
    save_before_after,
    save_heatmap,
    save_image_panels,
    save_push_overview,
    save_registration,
    save_roc_pr,
    save_stage_figures,
    save_timeline,
    save_tof_frame,
)
from ._plan import (
    cell_model_for,
    load_trajectories,
    plan_detected,
    plan_scene,
)
from ._register import (
    RECORD_NAME,
    register,
)

__all__ = [
    "RECORD_NAME",
    "cell_model_for",
    "detect",
    "evaluate",
    "load_trajectories",
    "parse_params",
    "plan_detected",
    "plan_scene",
    "pyplot",
    "register",
    "save_before_after",
    "save_heatmap",
    "save_image_panels",
    "save_push_overview",
    "save_registration",
    "save_roc_pr",
    "save_stage_figures",
    "save_timeline",
    "save_tof_frame",
    "staged_output",
]
