"""The cycle runner's verbs, faults and backstop, with fast stand-in stages on real mocks.

The stages here command real mock devices (on a clock ten times real time, so that moves
still take time to interrupt) and call the checkpoint as the real stages do; the real stages
run end to end in test_stages.py and test_split_cell.py.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from clutterscope.drivers import SimClock
from clutterscope.drivers.mock import (
    HOME_JOINTS,
    CellGeometry,
    MockArm,
    MockLamp,
    MockLampConfig,
    MockPushbroom,
    MockRail,
    MockTof,
)
from clutterscope.orchestrator.common import TransitionError
from clutterscope.orchestrator.common._state import STAGE_STATES, CycleState
from clutterscope.orchestrator.cycle import CycleRunner, CycleSpec, Interlock
from clutterscope.orchestrator.cycle._stages import STAGES, CellDrivers, CycleContext, CycleSettings
from clutterscope.plugins import load_registry

S = CycleState


@pytest.fixture
async def drivers() -> AsyncIterator[CellDrivers]:
    clock = SimClock(10.0)
    rail = MockRail(clock=clock)
    devices = CellDrivers(
        lamp=MockLamp(MockLampConfig(time_constant=0.01), clock=clock),
        rail=rail,
        pushbroom=MockPushbroom(rail=rail, clock=clock),
        tof=MockTof(clock=clock),
        arm=MockArm(clock=clock),
    )
    entered = []
    for d in (devices.lamp, devices.rail, devices.pushbroom, devices.tof, devices.arm):
        entered.append(await d.__aenter__())
    try:
        yield devices
    finally:
        for d in reversed(entered):
            await d.__aexit__(None, None, None)


class Stages:
    """Stand-in stages: each commands a device and passes a safe point halfway."""

    def __init__(self) -> None:
        self.ran: list[str] = []
        self.entered = {name: asyncio.Event() for name in STAGES}
        self.hold = {name: asyncio.Event() for name in STAGES}
        for event in self.hold.values():
            event.set()
        self.fail_in: str | None = None
        self.long_push = False

    def functions(self):
        return {name: self._make(name) for name in STAGES}

    def _make(self, name: str):
        async def stage(ctx: CycleContext) -> dict:
            d = ctx.drivers
            self.entered[name].set()
            await self.hold[name].wait()
            if name == "prepare":
                await d.lamp.ensure_on()
                await d.lamp.wait_for_warm(timeout=5)
                ctx.commanded(d.rail)
                await d.rail.home(timeout=30)
            if name in ("scan", "rescan"):
                ctx.commanded(d.rail)
                await d.rail.move_to(0.5 if name == "scan" else 0.0, 0.1)
            await ctx.checkpoint(f"{name}.half")
            if name == "push":
                ctx.commanded(d.arm)
                q = np.array(HOME_JOINTS)
                q[0] += 1.0 if self.long_push else 0.01
                await d.arm.move_joints(q, 0.2)
            if name == self.fail_in:
                raise RuntimeError(f"{name} broke")
            self.ran.append(name)
            return {"stage": name}

        return stage


@pytest.fixture
def stages() -> Stages:
    return Stages()


@pytest.fixture
def make_runner(drivers, stages, tmp_path):
    registry = load_registry(entry_points=False)

    def make(**kwargs) -> CycleRunner:
        async def make_context(run, spec) -> CycleContext:
            return CycleContext(
                drivers=drivers,
                geometry=CellGeometry(),
                registry=registry,
                settings=spec.settings,
                run=run,
            )

        return CycleRunner(
            drivers,
            make_context,
            run_root=tmp_path / "runs",
            stop_timeout=1.0,
            stages=stages.functions(),
            **kwargs,
        )

    return make


SPEC = CycleSpec(settings=CycleSettings(), label="test")


def record(runner_run_path: Path) -> dict:
    return json.loads((runner_run_path / "run.json").read_text())


async def test_a_cycle_runs_every_stage_in_its_state_and_records_each_transition(
    make_runner, stages
):
    runner = make_runner()
    run = await runner.start(SPEC)
    await runner.wait()
    assert stages.ran == list(STAGES)
    assert runner.state is S.IDLE
    rec = record(run.path)
    assert rec["status"] == "succeeded"
    path = [t["to"] for t in rec["transitions"]]
    assert path == [STAGE_STATES[name].value for name in STAGES] + ["IDLE"]
    assert all(rec["stages"][name]["status"] == "completed" for name in STAGES)


async def test_start_is_refused_while_a_cycle_runs(make_runner, stages):
    runner = make_runner()
    stages.hold["scan"].clear()
    await runner.start(SPEC)
    await stages.entered["scan"].wait()
    with pytest.raises(TransitionError):
        await runner.start(SPEC)
    stages.hold["scan"].set()
    await runner.wait()


@pytest.mark.parametrize("stage", STAGES)
async def test_pause_takes_effect_at_the_next_safe_point_and_resume_continues(
    make_runner, stages, stage
):
    runner = make_runner()
    stages.hold[stage].clear()
    run = await runner.start(SPEC)
    await stages.entered[stage].wait()
    runner.pause()
    assert runner.state is STAGE_STATES[stage]  # not yet: the stage is between safe points
    stages.hold[stage].set()
    for _ in range(200):
        if runner.state is S.PAUSED:
            break
        await asyncio.sleep(0.01)
    assert runner.state is S.PAUSED and runner.machine.paused_from is STAGE_STATES[stage]
    assert stage not in stages.ran
    runner.resume()
    await runner.wait()
    assert stages.ran == list(STAGES)
    rec = record(run.path)
    assert rec["status"] == "succeeded"
    reasons = [t["reason"] for t in rec["transitions"]]
    assert f"pause at {stage}.half" in reasons and f"resume at {stage}.half" in reasons


async def test_stop_ends_the_cycle_cleanly_at_the_next_safe_point(make_runner, stages):
    runner = make_runner()
    stages.hold["detect"].clear()
    run = await runner.start(SPEC)
    await stages.entered["detect"].wait()
    runner.stop()
    stages.hold["detect"].set()
    await runner.wait()
    assert runner.state is S.IDLE
    rec = record(run.path)
    assert rec["status"] == "stopped" and "detect.half" in rec["cause"]
    assert stages.ran == ["prepare", "scan", "register"]


async def test_abort_cancels_a_moving_stage_and_the_backstop_stops_the_rail(
    make_runner, stages, drivers
):
    runner = make_runner()
    run = await runner.start(SPEC)
    await stages.entered["scan"].wait()
    for _ in range(100):
        if drivers.rail.moving:
            break
        await asyncio.sleep(0.01)
    assert drivers.rail.moving
    await runner.abort("operator said so")
    assert not drivers.rail.moving
    assert runner.state is S.IDLE
    rec = record(run.path)
    assert rec["status"] == "failed" and rec["cause"] == "operator said so"
    assert rec["stages"]["scan"]["status"] == "failed"


async def test_estop_during_a_push_stops_the_arm_and_latches_until_reset(
    make_runner, stages, drivers
):
    runner = make_runner()
    stages.long_push = True
    run = await runner.start(SPEC)
    await stages.entered["push"].wait()
    for _ in range(300):
        if drivers.arm.moving:
            break
        await asyncio.sleep(0.01)
    assert drivers.arm.moving
    await runner.estop("big red button")
    assert not drivers.arm.moving and not drivers.rail.moving
    assert runner.state is S.ESTOPPED
    with pytest.raises(TransitionError):
        await runner.start(SPEC)
    rec = record(run.path)
    assert rec["status"] == "failed" and "big red button" in rec["cause"]
    assert rec["transitions"][-1]["to"] == "ESTOPPED"
    runner.reset()
    assert runner.state is S.IDLE
    stages.long_push = False
    await runner.start(SPEC)
    await runner.wait()
    assert runner.state is S.IDLE


async def test_an_estop_with_no_cycle_applies_the_lamp_policy(make_runner, drivers):
    runner = make_runner(lamp_policy="off_on_fault")
    await drivers.lamp.ensure_on()
    await runner.estop("big red button, idle")
    assert runner.state is S.ESTOPPED
    assert not drivers.lamp.state.on  # an e-stop is a fault: no 250 W lamp left on


async def test_a_failing_stage_faults_the_cycle_keeps_the_partial_run_and_reset_recovers(
    make_runner, stages
):
    runner = make_runner(lamp_policy="off_on_fault")
    stages.fail_in = "plan"
    run = await runner.start(SPEC)
    await runner.wait()
    assert runner.state is S.FAULTED
    rec = record(run.path)
    assert rec["status"] == "failed" and "plan broke" in rec["cause"]
    assert rec["stages"]["detect"]["status"] == "completed"
    assert rec["stages"]["plan"]["status"] == "failed"
    assert not runner.drivers.lamp.state.on  # the lamp policy ran
    with pytest.raises(TransitionError):
        await runner.start(SPEC)
    runner.reset()
    stages.fail_in = None
    await runner.start(SPEC)
    await runner.wait()
    assert runner.state is S.IDLE


async def test_a_stage_that_overruns_its_bound_faults_the_cycle_and_stops_motion(
    make_runner, stages
):
    runner = make_runner(stage_timeout=2.0)
    stages.hold["detect"].clear()  # a detector that never returns
    run = await runner.start(SPEC)
    await runner.wait()
    assert runner.state is S.FAULTED
    rec = record(run.path)
    assert rec["status"] == "failed"
    assert "stage detect did not finish within 2 s" in rec["cause"]
    assert rec["stages"]["detect"]["status"] == "failed"
    assert rec["stages"]["scan"]["status"] == "completed"
    assert not runner.drivers.rail.moving and not runner.drivers.arm.moving


async def test_time_paused_does_not_count_against_a_stage_bound(make_runner, stages):
    runner = make_runner(stage_timeout=2.0)
    stages.hold["plan"].clear()
    run = await runner.start(SPEC)
    await stages.entered["plan"].wait()
    runner.pause()
    stages.hold["plan"].set()
    for _ in range(200):
        if runner.state is S.PAUSED:
            break
        await asyncio.sleep(0.01)
    assert runner.state is S.PAUSED
    await asyncio.sleep(2.5)  # longer than the bound, all of it paused
    runner.resume()
    await runner.wait()
    assert record(run.path)["status"] == "succeeded"


async def test_a_protective_stop_mid_cycle_trips_the_interlock(make_runner, stages, drivers):
    runner = make_runner()
    stages.hold["detect"].clear()
    run = await runner.start(SPEC)
    await stages.entered["detect"].wait()
    drivers.arm.inject_protective_stop()
    for _ in range(200):
        if not runner.busy:
            break
        await asyncio.sleep(0.01)
    assert runner.state is S.FAULTED
    assert "protective stop" in record(run.path)["cause"]
    with pytest.raises(Interlock):
        runner.reset()
        await runner.start(SPEC)


async def test_a_lost_driver_node_blocks_start(make_runner):
    lost: list[str] = ["rail"]
    runner = make_runner(liveliness=lambda: lost)
    with pytest.raises(Interlock, match="rail"):
        await runner.start(SPEC)
    lost.clear()
    await runner.start(SPEC)
    await runner.wait()
    assert runner.state is S.IDLE


async def test_verbs_without_a_cycle_are_refused(make_runner):
    runner = make_runner()
    for verb in (runner.pause, runner.resume, runner.stop):
        with pytest.raises(TransitionError):
            verb()
    with pytest.raises(TransitionError):
        await runner.abort()
    with pytest.raises(TransitionError):
        runner.reset()
