"""The motion stage: push, driving each safe plan's trajectory on the arm and rail."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from clutterscope.planners import Trajectory, check_path

from ..runs import (
    jsonable,
    write_json_atomic,
)
from ..services import load_planning
from ._context import (
    CycleContext,
    FloatArray,
    StageError,
    cause,
    envelope,
    move_arm,
    move_rail,
    operation,
    refuse,
)

# Largest difference (rad, m) between the arm and rail now and where a push was planned from.
_PLAN_START_TOLERANCE = 1e-3
# Shortest straight-line move worth commanding, m.
_MIN_LINE = 1e-6


async def push(ctx: CycleContext) -> dict[str, Any]:
    """Execute up to `pushes` safe plans, in their order.

    The plans are the plan stage's, handed over in memory; a push stage run on its own reads
    them from plan/.

    Each push is recorded, in run.json's results and ``push/pushes.json``, with the motions
    that ran; a push that fails keeps its partial record with the cause.

    Raises:
        StageError: If the arm or rail is not where the plans start from.
        InputError: If there are no plans in memory and plan/ is missing or unreadable.
        DriverError: From the devices.
    """
    s = ctx.settings
    planning = ctx.products.planning
    planned = planning.pushes() if planning is not None else load_planning(ctx.run.path / "plan")
    safe = [
        (index, p.record, p.trajectory)
        for index, p in enumerate(planned)
        if p.record.get("safe") and p.trajectory is not None
    ]
    chosen = safe[: s.pushes]
    note = None
    if len(chosen) < s.pushes:
        note = f"{len(safe)} safe plan(s) for {s.pushes} push(es): ran {len(chosen)}"
        ctx.run.add_event("push.fewer_plans", note, safe=len(safe), pushes=s.pushes)
    records: list[dict[str, Any]] = []
    ctx.run.set_results(pushes=records)
    push_dir = ctx.run.subdir("push")
    write_json_atomic(push_dir / "pushes.json", {"pushes": records, "note": note})
    for n, (index, doc, trajectory) in enumerate(chosen):
        if n:
            await ctx.checkpoint("push")
        executed: list[dict[str, Any]] = []
        record = {
            "index": n,
            "plan": index,
            "target": doc.get("target"),
            "status": "running",
            "rail_position_m": doc.get("rail_position_m"),
            "start_world_m": doc.get("start_world_m"),
            "end_world_m": doc.get("end_world_m"),
            "direction_deg": doc.get("direction_deg"),
            "executed": executed,
        }
        records.append(record)
        started = time.perf_counter()
        try:
            with operation(ctx, "push.push", index=n, plan=index, target=record["target"]):
                await _execute_push(ctx, trajectory, executed, what=f"push {n}")
            record["status"] = "completed"
        except BaseException as exc:
            # What ran before the failure stays on record; the runner stops the devices.
            record.update(status="failed", cause=cause(exc))
            raise
        finally:
            record["wall_seconds"] = round(time.perf_counter() - started, 3)
            ctx.run.set_results(pushes=records)
            write_json_atomic(push_dir / "pushes.json", {"pushes": records, "note": note})
    summary = {
        "requested": s.pushes,
        "safe_plans": len(safe),
        "executed": len(records),
        "note": note,
    }
    ctx.run.stage_completed("push", **summary)
    return jsonable(summary)  # type: ignore[no-any-return]


async def _execute_push(
    ctx: CycleContext, trajectory: Trajectory, executed: list[dict[str, Any]], *, what: str
) -> None:
    """Drive one planned push: rail, then each segment of the trajectory, then the rail back.

    Joint-space segments (approach, retract, return) run as `move_joints` through waypoints
    of the planned path at most `waypoint_step` apart; straight segments (descend, push) as
    one `move_line` to the segment's end at the plan's peak tip speed on it. Each motion is
    appended to `executed` once done.
    """
    d, s = ctx.drivers, ctx.settings
    joints = trajectory.joints
    if joints.ndim != 2 or joints.shape[1] != 7 or len(joints) < 2:
        raise StageError(f"{what}: the trajectory is not a (K, 7) joint array")
    segments = np.asarray(trajectory.segments)
    start = joints[0]
    offset = max(abs(d.rail.position - start[0]), float(np.abs(d.arm.joints - start[1:]).max()))
    if offset > _PLAN_START_TOLERANCE:
        raise StageError(
            f"{what}: the arm and rail are {offset:.4f} (rad or m) from where the push was "
            "planned from; plan again"
        )
    push_rail = float(joints[segments == "push"][0, 0]) if np.any(segments == "push") else None
    if push_rail is None:
        raise StageError(f"{what}: the trajectory has no push segment")
    await move_rail(ctx, push_rail, what=f"{what}: the rail move to the push")
    executed.append({"segment": "rail", "to_m": push_rail})
    previous = 0
    for name in dict.fromkeys(trajectory.segments):
        indices = np.flatnonzero(segments == name)
        # The segment's samples, from the one before it (where the previous segment ended).
        span = indices if indices[0] == previous else np.r_[previous, indices]
        previous = int(indices[-1])
        path = joints[span]
        if name in ("descend", "push"):
            speed = _peak_tip_speed(ctx, path, trajectory.times[span])
            target = ctx.kinematics.forward(path[-1, 1:])
            origin = ctx.kinematics.forward(path[0, 1:])
            length = float(np.linalg.norm(target[:3, 3] - origin[:3, 3]))
            if length > _MIN_LINE:
                env = envelope(ctx)
                if name == "push":  # the push itself may go down to the push height
                    env = dataclasses.replace(env, clearance=env.push_height)
                reasons = list(check_path(env, path).reasons)
                if not speed <= env.max_tool_speed:
                    reasons.append(
                        f"tool speed {speed:.3f} m/s over the {env.max_tool_speed} m/s allowed"
                    )
                refuse(ctx, f"{what}: the {name} line", reasons)
                ctx.commanded(d.arm)
                await d.arm.move_line(target, speed, timeout=s.move_timeout)
            executed.append({"segment": name, "length_m": length, "speed": speed})
        else:
            waypoints = _waypoints(path[:, 1:], s.waypoint_step)
            for q in waypoints:
                await move_arm(ctx, q, what=f"{what}: the {name} move")
            executed.append({"segment": name, "waypoints": len(waypoints)})
    final_rail = float(joints[-1, 0])
    await move_rail(ctx, final_rail, what=f"{what}: the rail move back")
    executed.append({"segment": "rail", "to_m": final_rail})


def _peak_tip_speed(ctx: CycleContext, path: FloatArray, times: FloatArray) -> float:
    """Largest flange speed along sampled joints (the tip's, as the tool keeps pointing down)."""
    positions = np.array([ctx.kinematics.forward(q[1:])[:3, 3] for q in path])
    dt = np.diff(times)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    speeds = steps[dt > 0] / dt[dt > 0]
    peak = float(speeds.max()) if speeds.size else 0.0
    if not math.isfinite(peak) or peak <= 0:
        raise StageError("a straight segment of the plan has no speed")
    return peak


def _waypoints(path: FloatArray, step: float) -> list[FloatArray]:
    """Samples of a joint path, its start excluded and its end included, about `step` apart.

    Each waypoint is the last sample within `step` (largest joint travel) of the previous
    one, so the straight joint-space moves between them stay close to the planned path.
    """
    chosen: list[FloatArray] = []
    anchor = 0
    for k in range(1, len(path)):
        if float(np.abs(path[k] - path[anchor]).max()) > step:
            anchor = k - 1 if k - 1 > anchor else k
            chosen.append(path[anchor])
    if len(path) > 1 and anchor != len(path) - 1:
        chosen.append(path[-1])
    return chosen
