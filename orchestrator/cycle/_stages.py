"""What one cycle does: the stage coroutines, written against the driver Protocols.

Each stage is ``async def NAME(ctx: CycleContext) -> dict``: it commands the devices in
`ctx.drivers` (the in-process mocks of a `SimulatedCell`, or the bus proxies, which satisfy
the same Protocols), writes its files into the run folder, records its JSON-ready summary with
``ctx.run.stage_completed(NAME, **summary)`` and returns that summary. The runner (the lead's
state machine) calls ``stage_started`` / ``stage_failed`` and records the transitions;
`run_stage` does the same for a caller without one (tests, replays).

Order (`STAGES`, from `_state.STAGE_TABLE`), files and what each stage leaves the cell in:

1. `prepare`: lamp on and warm, rail homed, arm and rail at the ToF home pose, dark
   reference (shutter closed) and white reference (a slow sweep over the Spectralon tile)
   in ``scan/dark.hdr`` and ``scan/white.hdr``. Ends at home.
2. `scan`: the ToF frame from home (``scan/tof_rgb.png``, ``scan/tof_depth.npy``), then
   every pass: arm to its scan pose, rail to its start, the rail sweeps while pushbroom lines
   stream to ``scan/pass_<k>.hdr/.bil`` one line at a time, each with its measured pose;
   ``scan/cameras.json`` as perception's `open_scan` reads it (``"poses": "measured"``);
   with a truth source, ``scan/truth/``. Ends at home.
3. `register`: perception's `register_scan` in a worker thread; ``scene/`` (save_scene) and
   ``scene/registration.json``.
4. `detect`: the configured detector plugin, as ``clutterscope detect --out`` does, into
   ``detect/``; AUC of ROC and PR against the truth when there is one.
5. `plan`: the planner plugin on the top targets for the cell as it is now; every plan
   checked with `check_plan` here; ``plan/plans.json``, ``plans.png``, ``trajectories.npz``.
6. `push`: up to `CycleSettings.pushes` safe plans, each rail first, then approach, descend,
   push, retract and return, driven from the plan's sampled trajectory; what ran in
   ``push/pushes.json`` and run.json's results. Ends at home.
7. `rescan`: the scan again into ``rescan/`` (``"full"``, with this cycle's references
   linked in, not registered) or the ToF frame only (``"tof"``); the exposed anomaly pixels
   before and after, from the truth source.
8. `report`: the summary into run.json's results, and ``report.html`` when
   `clutterscope.orchestrator.runs._report` is installed.

The exposure measure (the paper's Table 1; docs/method.md, "Exposure measurement") is the
count of anomaly pixels in the truth source's mask of the ToF frame the stage captured from
home: the pixels `TruthSource.tof_truth` marks, the same count
`TruthSource.visible_anomaly_pixels` gives for the home view, without a second ray cast.
Without a truth source every truth output and measure is skipped.

Every stage calls ``ctx.commanded(device)`` before commanding a device (the runner's
stop-on-fault backstop), ``await ctx.checkpoint(where)`` at its safe points (between passes,
between pushes; the runner pauses or stops there) and ``ctx.emit(name, payload)`` with
progress events named ``<stage>.<operation>.started|completed|failed``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import inspect
import json
import logging
import math
import os
import shutil
import time
import warnings
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from contextlib import aclosing, asynccontextmanager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from clutterscope.core import (
    DEFAULT_LINE_CAMERA,
    HOME_JOINTS,
    SCAN_FILES,
    CellGeometry,
    LineCamera,
    PassPlan,
    cameras_document,
    tof_entry,
)
from clutterscope.detectors import save_scene
from clutterscope.drivers import (
    Arm,
    IkStatus,
    Lamp,
    Pushbroom,
    PushbroomLine,
    Rail,
    Tof,
    TofFrame,
    Ur3eKinematics,
)
from clutterscope.perception import (
    PerceptionError,
    RegistrationWarning,
    open_envi,
    register_scan,
)
from clutterscope.planners import Trajectory
from clutterscope.plugins import PluginRegistry

from ..common import STAGE_NAMES, STAGE_TABLE, UserError
from ..config import CycleSettings
from ..runs import (
    EnviLineWriter,
    RunStore,
    WriterOverflowError,
    jsonable,
    write_json_atomic,
)
from ..services import RECORD_NAME, cell_model_for, load_trajectories, plan_detected, staged_output
from ..services import detect as detect_scene
from ._truth import PassTruthSource, TruthSource

__all__ = [
    "STAGES",
    "STAGE_FUNCTIONS",
    "CellDrivers",
    "CycleContext",
    "CycleSettings",
    "StageError",
    "detect",
    "pass_plans",
    "plan",
    "prepare",
    "push",
    "register",
    "report",
    "rescan",
    "run_stage",
    "scan",
]

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

STAGES: tuple[str, ...] = STAGE_NAMES
"""The stages of one cycle, in order (`_state.STAGE_TABLE`, states PREPARING ... REPORTING)."""

# The white reference must be clearly brighter than the dark one; less means the lamp is off
# or the tile is not under the camera (12-bit counts).
_WHITE_MIN_SIGNAL = 100.0
# Extra exposures of travel on the white sweep, so it yields `reference_lines` lines before
# the rail stops.
_WHITE_SPARE_LINES = 4
# Largest difference (rad, m) between the arm and rail now and where a push was planned from.
_PLAN_START_TOLERANCE = 1e-3
# Largest change of the flange pose (m, and rotation matrix entries) during a sweep.
_ARM_DRIFT = 1e-5
# Shortest straight-line move worth commanding, m.
_MIN_LINE = 1e-6


class StageError(RuntimeError):
    """A stage cannot do its work: an inconsistent stream, an unreachable pose, no data."""


@dataclass
class CellDrivers:
    """The five devices of a cell, each satisfying its kind's Protocol."""

    lamp: Lamp
    rail: Rail
    pushbroom: Pushbroom
    tof: Tof
    arm: Arm

    def items(self) -> list[tuple[str, object]]:
        """``(kind, device)`` pairs in connect order."""
        return [(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)]


async def _no_checkpoint(where: str) -> None:
    del where


def _no_commanded(device: object) -> None:
    del device


def _no_emit(name: str, payload: dict[str, Any]) -> None:
    del name, payload


@dataclass
class CycleContext:
    """Everything a stage works with.

    Attributes:
        drivers: The cell's devices.
        geometry: The cell's calibration (`CellGeometry` for the simulated cell).
        registry: Plugin registry; detector and planner are looked up by name.
        settings: What the cycle does.
        run: The run's store.
        truth: Ground truth when the cell is simulated, else None.
        seed: Seed of the pass-length variation (`pass_plans`).
        checkpoint: Awaited at every safe point inside a stage with where it is
            ("scan.pass", "push"); the runner pauses or raises there.
        commanded: Called with each device before it is commanded (the stop backstop).
        emit: Progress events ``(name, payload)``.
        kinematics: The arm's kinematics (IK of scan and home poses).
        line_intrinsics: The pushbroom's calibration, for cameras.json and the line period.
    """

    drivers: CellDrivers
    geometry: CellGeometry
    registry: PluginRegistry
    settings: CycleSettings
    run: RunStore
    truth: TruthSource | None = None
    seed: int = 0
    checkpoint: Callable[[str], Awaitable[None]] = _no_checkpoint
    commanded: Callable[[object], None] = _no_commanded
    emit: Callable[[str, dict[str, Any]], None] = _no_emit
    kinematics: Ur3eKinematics = field(default_factory=Ur3eKinematics)
    line_intrinsics: LineCamera = DEFAULT_LINE_CAMERA


def pass_plans(
    settings: CycleSettings, seed: int = 0, *, line_period: float | None = None
) -> list[PassPlan]:
    """The cycle's pass plans, in the style of `clutterscope.sim.default_passes`.

    `settings.passes` passes `pass_spacing` apart across the track, centred on
    `pass_centre_x`, each from `scan_y_start` towards `scan_y_end` at `scan_speed`; pass
    lengths vary by up to +/- 10 lines (the paper's section 4.3), drawn from `seed`. With the
    default settings these are exactly ``default_passes(seed)``.

    Raises:
        ValueError: If the scan is too short for a pass of two lines.
    """
    period = DEFAULT_LINE_CAMERA.line_period if line_period is None else line_period
    rng = np.random.default_rng(seed + 7)
    nominal = round((settings.scan_y_start - settings.scan_y_end) / (settings.scan_speed * period))
    if nominal - 10 < 2:
        raise ValueError(
            f"a pass of {settings.scan_y_start - settings.scan_y_end:.3f} m at "
            f"{settings.scan_speed} m/s has {nominal} lines; too short for the +/- 10 line "
            "variation"
        )
    offsets = np.arange(settings.passes) - (settings.passes - 1) / 2
    return [
        PassPlan(
            x=round(settings.pass_centre_x + settings.pass_spacing * float(offset), 9),
            y_start=settings.scan_y_start,
            n_lines=nominal + int(rng.integers(-10, 11)),
            height=settings.scan_height,
            speed=settings.scan_speed,
            line_period=period,
        )
        for offset in offsets
    ]


# --- helpers --------------------------------------------------------------------------------


def _emit(ctx: CycleContext, name: str, payload: dict[str, Any]) -> None:
    try:
        ctx.emit(name, jsonable(payload))
    except Exception:  # observers never affect the cycle (docs/architecture.md, "Contracts")
        logger.exception("progress observer failed on %s", name)


@contextmanager
def _operation(ctx: CycleContext, name: str, **payload: Any) -> Iterator[dict[str, Any]]:
    """Emit ``<name>.started``, then ``.completed`` with what the block added, or ``.failed``."""
    _emit(ctx, f"{name}.started", payload)
    info: dict[str, Any] = dict(payload)
    try:
        yield info
    except BaseException as exc:
        _emit(ctx, f"{name}.failed", {**payload, "cause": _cause(exc)})
        raise
    _emit(ctx, f"{name}.completed", info)


def _cause(exc: BaseException) -> str:
    if isinstance(exc, asyncio.CancelledError):
        return "cancelled"
    return f"{type(exc).__name__}: {exc}"


def _ik(ctx: CycleContext, base_T_tool: FloatArray, seed: npt.ArrayLike, what: str) -> FloatArray:
    result = ctx.kinematics.inverse(base_T_tool, seed)
    if not result.ok:
        where = np.round(np.asarray(base_T_tool)[:3, 3], 4).tolist()
        why = "joint limits" if result.status is IkStatus.JOINT_LIMITS else result.status.value
        raise StageError(f"{what}: no IK solution for the flange at {where} m ({why})")
    return np.asarray(result.q, dtype=np.float64)


def _home(ctx: CycleContext) -> tuple[float, FloatArray]:
    """Rail position and joints of the ToF home pose."""
    rail, pose = ctx.geometry.tof_home()
    return rail, _ik(ctx, pose, HOME_JOINTS, "the ToF home pose")


async def _move_arm(ctx: CycleContext, q: npt.ArrayLike) -> None:
    arm = ctx.drivers.arm
    ctx.commanded(arm)
    await arm.move_joints(q, ctx.settings.joint_speed, timeout=ctx.settings.move_timeout)


async def _move_rail(ctx: CycleContext, position: float, speed: float | None = None) -> None:
    rail = ctx.drivers.rail
    ctx.commanded(rail)
    await rail.move_to(
        float(position),
        ctx.settings.move_speed if speed is None else speed,
        timeout=ctx.settings.move_timeout,
    )


async def _go_home(ctx: CycleContext) -> None:
    """Arm first (it folds up over the table), then the rail, to the ToF home pose."""
    rail, q = _home(ctx)
    await _move_arm(ctx, q)
    await _move_rail(ctx, rail)


def _unwrap(group: BaseExceptionGroup[BaseException]) -> BaseException:
    """The one exception of a task group's failure, or a `StageError` naming them all."""
    leaves: list[BaseException] = []

    def walk(exc: BaseException) -> None:
        if isinstance(exc, BaseExceptionGroup):
            for inner in exc.exceptions:
                walk(inner)
        else:
            leaves.append(exc)

    walk(group)
    if len(leaves) == 1:
        return leaves[0]
    error = StageError("; ".join(_cause(e) for e in leaves))
    error.__cause__ = group
    return error


@dataclass
class _Sweep:
    """What one sweep recorded (no counts: those went to the writer)."""

    seq: list[int] = field(default_factory=list)
    timestamps: list[float] = field(default_factory=list)
    rail_positions: list[float] = field(default_factory=list)
    poses: list[FloatArray] = field(default_factory=list)


async def _sweep(
    ctx: CycleContext,
    writer: EnviLineWriter,
    *,
    rail_end: float,
    speed: float,
    what: str,
    max_lines: int | None = None,
    poses: bool = True,
) -> _Sweep:
    """Sweep the rail to `rail_end` at `speed` while the pushbroom's lines go to `writer`.

    Each line is written as it arrives; with `poses`, its pose is taken from its rail
    position and the arm's flange pose. The arm holds still during a sweep: its pose is read
    at the start and checked again at the end. With `max_lines`, the stream is closed once
    that many lines are in and the rail completes its move.

    Raises:
        StageError: On a sequence gap or repeat, a line that breaks the contract, a writer
            that fell too far behind the camera (a slow disk), or an arm that moves during
            the sweep.
    """
    rail, pushbroom, arm = ctx.drivers.rail, ctx.drivers.pushbroom, ctx.drivers.arm
    s = ctx.settings
    record = _Sweep()
    if arm.moving:
        raise StageError(f"{what}: the arm is moving; a sweep needs it still")
    flange = np.array(arm.base_T_tool, dtype=np.float64)

    def take(line: PushbroomLine) -> None:
        if record.seq and line.seq != record.seq[-1] + 1:
            kind = "repeat" if line.seq <= record.seq[-1] else "gap"
            raise StageError(
                f"{what}: pushbroom line sequence {kind}: seq {line.seq} after "
                f"{record.seq[-1]} (line {len(record.seq)}); lines were lost or duplicated"
            )
        try:
            line.validate()
            writer.write(line.counts)
        except (ValueError, WriterOverflowError) as exc:
            raise StageError(f"{what}: line seq {line.seq}: {exc}") from exc
        record.seq.append(int(line.seq))
        record.timestamps.append(float(line.timestamp))
        record.rail_positions.append(float(line.rail_position))
        if poses:
            record.poses.append(ctx.geometry.world_T_camera(line.rail_position, flange))

    async def collect() -> None:
        async with aclosing(pushbroom.lines(timeout=s.line_timeout)) as stream:
            async for line in stream:
                take(line)
                if max_lines is not None and len(record.seq) >= max_lines:
                    break

    travel = abs(rail_end - rail.position)
    ctx.commanded(pushbroom)
    ctx.commanded(rail)
    try:
        async with asyncio.TaskGroup() as group:
            group.create_task(collect())
            group.create_task(
                rail.move_to(rail_end, speed, timeout=travel / speed + s.sweep_margin)
            )
    except BaseExceptionGroup as failure:
        raise _unwrap(failure) from None
    drift = np.abs(np.asarray(arm.base_T_tool, dtype=np.float64) - flange).max()
    if drift > _ARM_DRIFT:
        raise StageError(
            f"{what}: the arm's flange pose changed by {drift:.2e} during the sweep; "
            "the line poses are not known"
        )
    return record


@asynccontextmanager
async def _line_writer(
    header: Path, wavelengths: npt.ArrayLike, *, description: str
) -> AsyncIterator[EnviLineWriter]:
    """An `EnviLineWriter` closed in a worker thread.

    Closing waits for the writer's thread to drain its queue (up to 90 MB of lines) and
    fsyncs a pass of ~160 MB: 60-130 ms that kept the daemon's loop from answering `status`
    in SCANNING (benchmarks/bench_soak.py --loop-debug).
    """
    writer = EnviLineWriter(header, wavelengths, description=description)
    try:
        yield writer
    finally:
        await asyncio.to_thread(writer.close)


def _write_rgb(path: Path, rgb: npt.NDArray[np.uint8]) -> None:
    import cv2

    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[:, :, ::-1])):
        raise StageError(f"{path}: could not write the image")


def _write_mask(path: Path, mask: npt.NDArray[np.bool_]) -> None:
    import cv2

    if not cv2.imwrite(str(path), mask.astype(np.uint8) * 255):
        raise StageError(f"{path}: could not write the mask")


def _save_npy(path: Path, array: npt.NDArray[Any]) -> None:
    """`np.save` via a temporary file and a rename, so a reader never sees half a file."""
    temp = path.with_name(f".{path.name}.tmp")
    with open(temp, "wb") as handle:
        np.save(handle, array)
    os.replace(temp, path)


def _link_or_copy(source: Path, target: Path) -> None:
    target.unlink(missing_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


# --- 1. prepare -----------------------------------------------------------------------------


async def prepare(ctx: CycleContext) -> dict[str, Any]:
    """Lamp on and warm, rail homed, arm home, fresh dark and white references in scan/.

    Raises:
        StageError: If the white reference is no brighter than the dark one, or a pose is
            out of reach.
        DriverError: From the devices (timeouts included).
    """
    d, s = ctx.drivers, ctx.settings
    scan_dir = ctx.run.subdir("scan")
    wavelengths = d.pushbroom.wavelengths
    with _operation(ctx, "prepare.lamp") as info:
        ctx.commanded(d.lamp)
        await d.lamp.ensure_on(timeout=s.move_timeout)
        await d.lamp.wait_for_warm(timeout=s.warm_timeout)
        info["warm_fraction"] = d.lamp.state.warm_fraction
    with _operation(ctx, "prepare.home"):
        ctx.commanded(d.rail)
        await d.rail.home(timeout=s.move_timeout)
        await _go_home(ctx)

    with _operation(ctx, "prepare.dark", lines=s.reference_lines) as info:
        ctx.commanded(d.pushbroom)
        dark = await d.pushbroom.dark_reference(s.reference_lines, timeout=s.move_timeout)
        if dark.ndim != 3 or dark.shape[0] != s.reference_lines:
            raise StageError(
                f"dark reference: shape {dark.shape}, expected {s.reference_lines} lines"
            )
        async with _line_writer(
            scan_dir / SCAN_FILES.dark, wavelengths, description="dark reference, shutter closed"
        ) as writer:
            writer.write_block(dark)
        dark_mean = float(await asyncio.to_thread(dark.mean))
        del dark
        info["mean_counts"] = dark_mean

    with _operation(ctx, "prepare.white", lines=s.reference_lines) as info:
        white = await _white_reference(ctx, scan_dir / SCAN_FILES.white, wavelengths)
        info.update(white)
    if white["mean_counts"] - dark_mean < _WHITE_MIN_SIGNAL:
        raise StageError(
            f"the white reference ({white['mean_counts']:.0f} counts) is not brighter than the "
            f"dark one ({dark_mean:.0f}): is the lamp on and the tile at {s.white_tile} m?"
        )
    with _operation(ctx, "prepare.home"):
        await _go_home(ctx)
    summary = {
        "lamp_warm_fraction": round(d.lamp.state.warm_fraction, 6),
        "dark": {"file": "scan/dark.hdr", "lines": s.reference_lines, "mean_counts": dark_mean},
        "white": {"file": "scan/white.hdr", **white},
    }
    ctx.run.stage_completed("prepare", **summary)
    return jsonable(summary)  # type: ignore[no-any-return]


async def _white_reference(
    ctx: CycleContext, header: Path, wavelengths: FloatArray
) -> dict[str, Any]:
    """Sweep slowly over the white tile, keeping `reference_lines` lines."""
    s, geometry = ctx.settings, ctx.geometry
    period = ctx.line_intrinsics.line_period
    x, y = s.white_tile
    half = s.white_sweep / 2.0
    n = s.reference_lines
    speed = s.white_sweep / ((n + _WHITE_SPARE_LINES) * period)
    # The camera held over the tile as for a pass: the flange pose from the pass geometry.
    pose = geometry.scan_pose(
        PassPlan(x=x, y_start=y + half, n_lines=2, height=s.scan_height, speed=speed)
    )
    rail_end = geometry.rail_position_for_base_y(y - half)
    q = _ik(ctx, pose.base_T_tool, ctx.drivers.arm.joints, "the white reference pose")
    await _move_arm(ctx, q)
    await _move_rail(ctx, pose.rail_start)
    async with _line_writer(
        header, wavelengths, description="white reference over the Spectralon tile"
    ) as writer:
        record = await _sweep(
            ctx,
            writer,
            rail_end=rail_end,
            speed=speed,
            what="white reference",
            max_lines=n,
            poses=False,
        )
    got = len(record.seq)
    # The reference is a mean over lines: fewer than asked (a camera whose frames come slower
    # than its line period, as a split simulated node on a loaded machine) is noisier, not
    # wrong. Too few to average is a fault.
    if got < max(2, n // 4):
        raise StageError(f"white reference: the sweep over the tile gave {got} lines of {n}")
    if got < n:
        ctx.run.add_event("short_reference", f"white reference: {got} lines of {n} over the tile")
    mean = await asyncio.to_thread(_mean_counts, header)
    return {
        "lines": got,
        "mean_counts": mean,
        "rail_speed": speed,
        "camera_y": [y + half, y - half],
    }


def _mean_counts(header: Path) -> float:
    raw = open_envi(header)
    return float(raw.mean_line().mean())


# --- 2. scan --------------------------------------------------------------------------------


async def scan(ctx: CycleContext) -> dict[str, Any]:
    """The ToF frame from home and every pass into scan/, with cameras.json and truth/.

    Raises:
        StageError: On a line-stream gap or repeat, a pass of fewer than two lines, an
            unreachable scan pose, or missing references (run `prepare` first).
        DriverError: From the devices.
    """
    folder = ctx.run.subdir("scan")
    summary = await _scan_into(ctx, folder, stage="scan")
    if summary.get("visible_anomaly_pixels") is not None:
        ctx.run.set_results(exposed_before_px=summary["visible_anomaly_pixels"])
    ctx.run.stage_completed("scan", **summary)
    return summary


async def _tof_into(
    ctx: CycleContext, folder: Path, *, stage: str
) -> tuple[TofFrame, dict[str, Any]]:
    """Home, capture the ToF frame into `folder`; its truth into `folder`/truth/."""
    d, s = ctx.drivers, ctx.settings
    with _operation(ctx, f"{stage}.tof") as info:
        await _go_home(ctx)
        ctx.commanded(d.tof)
        frame = await d.tof.capture(timeout=s.move_timeout)
        try:
            frame.validate()
        except ValueError as exc:
            raise StageError(f"ToF frame: {exc}") from exc
        _write_rgb(folder / SCAN_FILES.tof_rgb, frame.rgb)
        depth = np.where(np.isfinite(frame.depth), frame.depth, 0.0).astype(np.float32)
        _save_npy(folder / SCAN_FILES.tof_depth, depth)
        tof = tof_entry(frame.intrinsics, frame.world_T_camera)
        info["no_return_fraction"] = float(np.mean(depth <= 0))
        if ctx.truth is not None:
            truth = await ctx.truth.tof_truth(frame.world_T_camera, frame.intrinsics)
            truth_dir = folder / SCAN_FILES.truth
            truth_dir.mkdir(exist_ok=True)
            _write_mask(truth_dir / SCAN_FILES.tof_anomaly_mask, truth.anomaly_mask)
            _save_npy(truth_dir / SCAN_FILES.tof_object_ids, truth.object_ids)
            described = await ctx.truth.describe()
            tof["visible_anomaly_pixels"] = truth.anomaly_pixels
            tof["scenario"] = described.get("scenario")
            tof["seed"] = described.get("seed")
            info["visible_anomaly_pixels"] = truth.anomaly_pixels
    return frame, tof


async def _scan_into(ctx: CycleContext, folder: Path, *, stage: str) -> dict[str, Any]:
    d, s = ctx.drivers, ctx.settings
    for reference in (SCAN_FILES.dark, SCAN_FILES.white):
        if not (folder / reference).is_file():
            raise StageError(f"{folder / reference}: no reference; run the prepare stage first")
    _clear_scan(folder)
    frame, tof = await _tof_into(ctx, folder, stage=stage)
    scenario, seed = tof.pop("scenario", None), tof.pop("seed", None)
    visible = tof.pop("visible_anomaly_pixels", None)
    if scenario is not None and ctx.run.record.get("scenario") is None:
        ctx.run.set_scenario(str(scenario), int(seed or 0))

    cameras = cameras_document(
        tof,
        line_camera=ctx.line_intrinsics,
        wavelengths=d.pushbroom.wavelengths,
        poses="measured",
        passes=[],
    )
    cameras["warm_fraction"] = d.lamp.state.warm_fraction
    if scenario is not None:
        cameras.update(scenario=scenario, seed=seed, visible_anomaly_pixels=visible)
    want_uv = s.registration_truth and isinstance(ctx.truth, PassTruthSource)
    uv_files: list[dict[str, Any]] = []
    plans = pass_plans(s, ctx.seed, line_period=ctx.line_intrinsics.line_period)
    lines: list[int] = []
    for k, plan in enumerate(plans):
        if k:
            await ctx.checkpoint(f"{stage}.pass")
        with _operation(ctx, f"{stage}.pass", index=k, planned_lines=plan.n_lines) as info:
            meta = await _one_pass(ctx, folder, k, plan, stage)
            info["lines"] = meta["lines"]
            lines.append(meta["lines"])
            if want_uv:
                assert isinstance(ctx.truth, PassTruthSource)
                uv = await ctx.truth.pass_tof_uv(
                    meta["world_T_camera"], ctx.line_intrinsics, frame.world_T_camera,
                    frame.intrinsics,
                )  # fmt: skip
                uv_file = folder / SCAN_FILES.truth / SCAN_FILES.pass_truth(k, "tof_uv")
                await asyncio.to_thread(_save_npy, uv_file, uv)
                uv_files.append(SCAN_FILES.truth_index_entry(k, ("tof_uv",)))
            cameras["pushbroom"]["passes"].append(meta)
            # Rewritten after every pass: a killed run's folder describes the passes it holds.
            cameras_file = folder / SCAN_FILES.cameras
            await asyncio.to_thread(write_json_atomic, cameras_file, cameras, indent=None)
    if want_uv:
        write_json_atomic(folder / SCAN_FILES.truth / SCAN_FILES.truth_index, {"passes": uv_files})
    with _operation(ctx, f"{stage}.home"):
        await _go_home(ctx)
    return jsonable(  # type: ignore[no-any-return]
        {
            "folder": folder.name,
            "passes": len(plans),
            "lines": lines,
            "poses": "measured",
            "visible_anomaly_pixels": visible,
            "pass_truth": want_uv,
        }
    )


def _clear_scan(folder: Path) -> None:
    """Remove what an earlier attempt at this scan left (its references stay)."""
    for path in folder.iterdir():
        if path.name == SCAN_FILES.truth and path.is_dir():
            shutil.rmtree(path)
        elif path.name == SCAN_FILES.cameras or SCAN_FILES.is_pass_file(path.name):
            path.unlink()


async def _one_pass(
    ctx: CycleContext, folder: Path, k: int, plan: PassPlan, stage: str
) -> dict[str, Any]:
    d, geometry = ctx.drivers, ctx.geometry
    pose = geometry.scan_pose(plan)
    q = _ik(ctx, pose.base_T_tool, d.arm.joints, f"pass {k}'s scan pose")
    await _move_arm(ctx, q)
    await _move_rail(ctx, pose.rail_start)
    async with _line_writer(
        folder / SCAN_FILES.pass_header(k),
        d.pushbroom.wavelengths,
        description=f"raw pass {k} ({stage})",
    ) as writer:
        record = await _sweep(
            ctx, writer, rail_end=pose.rail_end, speed=plan.speed, what=f"{stage} pass {k}"
        )
    if len(record.seq) < 2:
        raise StageError(
            f"{stage} pass {k}: {len(record.seq)} lines arrived; a pass needs at least two"
        )
    return {
        **dataclasses.asdict(plan),
        "lines": len(record.seq),
        "seq": [record.seq[0], record.seq[-1]],
        "rail_start": pose.rail_start,
        "rail_end": pose.rail_end,
        # The rail's own readback at mid-exposure (m of rail travel), one per line.
        "rail_positions": record.rail_positions,
        "timestamps": record.timestamps,
        "world_T_camera": [p.tolist() for p in record.poses],
    }


# --- 3. register ----------------------------------------------------------------------------


async def register(ctx: CycleContext) -> dict[str, Any]:
    """Register scan/ onto its ToF frame in a worker thread; scene/ and registration.json.

    Raises:
        UserError: If the scan cannot be read or registered (the message names the file).
    """
    scan_dir = ctx.run.path / "scan"
    scene_dir = ctx.run.path / "scene"
    mode = ctx.settings.registration
    with _operation(ctx, "register.scene", mode=mode) as info:
        record = await asyncio.to_thread(_register_scan_folder, scan_dir, scene_dir, mode)
        info["coverage"] = record.get("coverage")
    error = record.get("reprojection_error_px")
    summary = {
        "mode": mode,
        "folder": scene_dir.name,
        "shape": record.get("shape"),
        "coverage": record.get("coverage"),
        "valid_fraction": record.get("valid_fraction"),
        "warnings": record.get("warnings", []),
        "reprojection_error_px": error.get("median") if isinstance(error, dict) else None,
        "truth": (scene_dir / "truth.png").is_file(),
        "timings": record.get("seconds", {}),
    }
    ctx.run.stage_completed("register", **summary)
    return jsonable(summary)  # type: ignore[no-any-return]


def _register_scan_folder(scan_dir: Path, out_dir: Path, mode: str) -> dict[str, Any]:
    """`orchestrator.services._register.register`, keeping the ToF anomaly mask of any scan.

    Perception reads a scan's truth only through ``truth/index.json``, which must then map
    every pass to the ToF frame (the costly per-pass truth); a run scanned without it still
    has the ToF anomaly mask, and the scene carries that mask so detect can score against it.
    """
    import cv2

    try:
        with warnings.catch_warnings():
            # Fallbacks are recorded in registration.json and logged; not printed twice.
            warnings.simplefilter("ignore", RegistrationWarning)
            registered = register_scan(scan_dir, mode=mode)  # type: ignore[arg-type]
    except PerceptionError as exc:
        raise UserError(str(exc)) from exc
    truth = registered.truth
    mask_path = scan_dir / SCAN_FILES.truth / SCAN_FILES.tof_anomaly_mask
    if truth is None and mask_path.is_file():
        image = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise UserError(f"{mask_path}: unreadable anomaly mask")
        truth = image > 127
    record = dict(registered.record)
    with staged_output(out_dir) as stage:
        save_scene(registered.scene, stage, truth=truth)
        (stage / RECORD_NAME).write_text(json.dumps(record, indent=1) + "\n")
    return record


# --- 4. detect ------------------------------------------------------------------------------


async def detect(ctx: CycleContext) -> dict[str, Any]:
    """The configured detector on scene/, written to detect/ as `clutterscope detect --out`.

    Raises:
        UserError: Unknown detector or parameters, or an unreadable scene.
    """
    s = ctx.settings
    scene_dir = ctx.run.path / "scene"
    out_dir = ctx.run.path / "detect"
    with _operation(ctx, "detect.detector", detector=s.detector) as info:
        result = await asyncio.to_thread(
            detect_scene,
            ctx.registry,
            scene_dir,
            detector=s.detector,
            params=dict(s.detector_params),
            out_dir=out_dir,
            targets=s.targets,
        )
        info.update(auc_roc=result.auc_roc, auc_pr=result.auc_pr)
    ctx.run.set_results(auc_roc=result.auc_roc, auc_pr=result.auc_pr)
    summary = {
        "detector": result.detector,
        "params": result.params,
        "folder": out_dir.name,
        "shape": list(result.shape),
        "fit_score_seconds": round(result.seconds, 3),
        "auc_roc": result.auc_roc,
        "auc_pr": result.auc_pr,
        "targets": len(result.targets),
    }
    ctx.run.stage_completed("detect", **summary)
    return jsonable(summary)  # type: ignore[no-any-return]


# --- 5. plan --------------------------------------------------------------------------------


async def plan(ctx: CycleContext) -> dict[str, Any]:
    """Plan pushes for the top targets with the cell as it is now; every plan checked here.

    Raises:
        UserError: Unknown planner or parameters, or no detect/ output to plan on.
    """
    s, d = ctx.settings, ctx.drivers
    model = cell_model_for(
        ctx.geometry,
        joints=d.arm.joints,
        rail=d.rail.position,
        rail_limits=d.rail.limits,
        kinematics=ctx.kinematics,
    )
    with _operation(ctx, "plan.planner", planner=s.planner) as info:
        outcome = await asyncio.to_thread(
            plan_detected,
            ctx.registry,
            ctx.run.path / "detect",
            cell=model,
            planner=s.planner,
            params=dict(s.planner_params),
            targets=s.targets,
            out_dir=ctx.run.path / "plan",
        )
        safe = sum(ok for ok, _ in outcome.verdicts)
        info.update(plans=len(outcome.plans), safe=safe)
    plans = outcome.to_dict()["plans"]
    summary = {
        "planner": s.planner,
        "folder": "plan",
        "plans": len(plans),
        "safe": safe,
        "planning_seconds": round(outcome.seconds, 3),
        "verdicts": [
            {
                "target": p["target"],
                "status": p["status"],
                "safe": p["safe"],
                "reasons": p["reasons"],
            }
            for p in plans
        ],
    }
    ctx.run.stage_completed("plan", **summary)
    return jsonable(summary)  # type: ignore[no-any-return]


# --- 6. push --------------------------------------------------------------------------------


async def push(ctx: CycleContext) -> dict[str, Any]:
    """Execute up to `pushes` safe plans of plan/, in their order.

    Each push is recorded, in run.json's results and ``push/pushes.json``, with the motions
    that ran; a push that fails keeps its partial record with the cause.

    Raises:
        StageError: If the arm or rail is not where the plans start from.
        UserError: If plan/ is missing or unreadable.
        DriverError: From the devices.
    """
    s = ctx.settings
    plan_dir = ctx.run.path / "plan"
    try:
        documents = json.loads((plan_dir / "plans.json").read_text())["plans"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UserError(f"{plan_dir}: no readable plans.json ({exc}); run the plan stage") from exc
    trajectories = load_trajectories(plan_dir)
    safe = [
        (index, doc)
        for index, doc in enumerate(documents)
        if doc.get("safe") and index in trajectories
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
    for n, (index, doc) in enumerate(chosen):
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
            with _operation(ctx, "push.push", index=n, plan=index, target=record["target"]):
                await _execute_push(ctx, trajectories[index], executed, what=f"push {n}")
            record["status"] = "completed"
        except BaseException as exc:
            # What ran before the failure stays on record; the runner stops the devices.
            record.update(status="failed", cause=_cause(exc))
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
    await _move_rail(ctx, push_rail)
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
                ctx.commanded(d.arm)
                await d.arm.move_line(target, speed, timeout=s.move_timeout)
            executed.append({"segment": name, "length_m": length, "speed": speed})
        else:
            waypoints = _waypoints(path[:, 1:], s.waypoint_step)
            for q in waypoints:
                await _move_arm(ctx, q)
            executed.append({"segment": name, "waypoints": len(waypoints)})
    final_rail = float(joints[-1, 0])
    await _move_rail(ctx, final_rail)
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


# --- 7. rescan ------------------------------------------------------------------------------


async def rescan(ctx: CycleContext) -> dict[str, Any]:
    """The after-action scan into rescan/ and the change in exposed anomaly pixels.

    ``"full"`` repeats the scan (ToF frame and every pass, with this cycle's references
    linked from scan/) but does not register it; ``"tof"`` captures the ToF frame only.

    Raises:
        StageError: As `scan` does.
    """
    s = ctx.settings
    folder = ctx.run.subdir("rescan")
    if s.rescan == "full":
        for reference in (SCAN_FILES.dark, SCAN_FILES.white):
            for suffix in (".hdr", ".bil"):
                source = (ctx.run.path / "scan" / reference).with_suffix(suffix)
                if not source.is_file():
                    raise StageError(f"{source}: no reference; run the prepare stage first")
                _link_or_copy(source, folder / source.name)
        summary = await _scan_into(ctx, folder, stage="rescan")
        after = summary.get("visible_anomaly_pixels")
    else:
        _frame, tof = await _tof_into(ctx, folder, stage="rescan")
        after = tof.pop("visible_anomaly_pixels", None)
        tof.pop("scenario", None)
        tof.pop("seed", None)
        write_json_atomic(
            folder / SCAN_FILES.cameras, {"tof": tof, "visible_anomaly_pixels": after}
        )
        summary = {"folder": folder.name, "passes": 0, "visible_anomaly_pixels": after}
    summary["mode"] = s.rescan
    before = ctx.run.results.get("exposed_before_px")
    change = None
    if after is not None:
        if before is None:
            ctx.run.add_event(
                "rescan.no_before", "no exposure measured before the pushes; no change computed"
            )
        elif before == 0:
            ctx.run.add_event(
                "rescan.no_change",
                "no anomaly pixel was exposed before the pushes: the change is undefined",
                exposed_after_px=after,
            )
        else:
            change = round(100.0 * (after - before) / before, 3)
        ctx.run.set_results(exposed_after_px=after, exposure_change_pct=change)
    summary.update(exposed_before_px=before, exposed_after_px=after, exposure_change_pct=change)
    ctx.run.stage_completed("rescan", **summary)
    return jsonable(summary)  # type: ignore[no-any-return]


# --- 8. report ------------------------------------------------------------------------------


async def report(ctx: CycleContext) -> dict[str, Any]:
    """The cycle's summary into run.json's results, and report.html when the module exists."""
    record = ctx.run.record
    stage_seconds = {
        name: entry.get("seconds")
        for name, entry in record["stages"].items()
        if entry.get("status") == "completed"
    }
    results = record["results"]
    ctx.run.set_results(
        stage_seconds=stage_seconds,
        pushes_executed=len(results.get("pushes") or []),
    )
    writer = _report_writer()
    report_path: str | None = None
    if writer is None:
        ctx.run.add_event("report.skipped", "no report module (orchestrator/runs/_report.py)")
    else:
        with _operation(ctx, "report.html"):
            written = await asyncio.to_thread(writer, ctx.run.path)
        report_path = Path(written).name
    ctx.run.set_results(report=report_path)
    summary = {"report": report_path, "stage_seconds": stage_seconds}
    ctx.run.stage_completed("report", **summary)
    return jsonable(summary)  # type: ignore[no-any-return]


def _report_writer() -> Callable[[Path], Path] | None:
    """`orchestrator.runs._report.write_report`, or None while that module is not installed."""
    try:
        from ..runs import write_report
    except ImportError as exc:
        if exc.name != f"{__package__}._report":
            raise  # the module exists but something it imports is broken: not ours to hide
        return None
    return write_report


StageFunction = Callable[[CycleContext], Awaitable[dict[str, Any]]]
"""A stage's coroutine: ``async def NAME(ctx) -> dict``."""


def _stage_functions() -> dict[str, StageFunction]:
    """Each record of `STAGE_TABLE` with the coroutine it names in this module."""
    functions: dict[str, StageFunction] = {}
    for stage in STAGE_TABLE:
        function = globals().get(stage.coroutine)
        if not inspect.iscoroutinefunction(function):
            raise RuntimeError(
                f"STAGE_TABLE: stage {stage.name!r} names {stage.coroutine!r}, which is not "
                f"a coroutine function of {__name__}"
            )
        functions[stage.name] = function
    return functions


STAGE_FUNCTIONS: dict[str, StageFunction] = _stage_functions()
"""Each stage's coroutine by name, in `STAGES` order (from `_state.STAGE_TABLE`).

The lookup `run_stage` uses and the runner copies when it is built (`CycleRunner(stages=)`
replaces it); a test may patch an entry before that.
"""


async def run_stage(ctx: CycleContext, name: str) -> dict[str, Any]:
    """Run one stage with its run.json bookkeeping: started, then completed or failed.

    For callers without the state machine's runner (tests, replays); re-raises a failure
    after recording it.

    Raises:
        KeyError: For a name not in `STAGES`.
    """
    function = STAGE_FUNCTIONS[name]
    ctx.run.stage_started(name)
    try:
        return await function(ctx)
    except BaseException as exc:
        ctx.run.stage_failed(name, _cause(exc))
        raise
