"""MockArm: joint and straight-line moves within the UR3e's limits, refusals, stops."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from clutterscope.drivers import (
    SPEED_LIMITS,
    DriverCommandError,
    DriverTimeoutError,
    InterlockTripped,
)
from clutterscope.drivers.mock import HOME_JOINTS, MockArm


async def sample_joints(arm: MockArm, clock, move, dt: float = 0.01) -> np.ndarray:
    """Run `move` while recording (time, joints) every `dt` of simulated time."""
    task = asyncio.create_task(move)
    samples = [np.r_[clock.now(), arm.joints]]
    while not task.done():
        await clock.sleep(dt)
        samples.append(np.r_[clock.now(), arm.joints])
    await task
    return np.array(samples)


def peak_joint_speed(samples: np.ndarray) -> np.ndarray:
    dt = np.diff(samples[:, 0])
    keep = dt > 1e-12
    return (np.abs(np.diff(samples[:, 1:], axis=0))[keep] / dt[keep, None]).max(axis=0)


@pytest.mark.parametrize(
    ("joint", "degrees"),
    [(0, 361.0), (0, -361.0), (1, 361.0), (2, 181.0), (2, -181.0), (3, 361.0), (5, -361.0)],
)
async def test_arm_refuses_joint_targets_beyond_the_ur3e_position_limits(clock, joint, degrees):
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS)
        target[joint] = math.radians(degrees)
        with pytest.raises(DriverCommandError) as info:
            await arm.move_joints(target, 0.5)
        assert info.value.code == "joint_limits"
        assert not arm.moving


async def test_arm_accepts_the_elbow_just_inside_its_limit(clock):
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS)
        target[2] = math.radians(179.0)
        await arm.move_joints(target, 1.0)
        np.testing.assert_allclose(arm.joints, target)


@pytest.mark.parametrize(
    ("joint", "speed_deg"), [(0, 181.0), (1, 181.0), (2, 181.0), (3, 361.0), (5, 361.0)]
)
async def test_arm_refuses_joint_speeds_beyond_the_ur3e_speed_limits(clock, joint, speed_deg):
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS)
        target[joint] += 0.5
        with pytest.raises(DriverCommandError) as info:
            await arm.move_joints(target, math.radians(speed_deg))
        assert info.value.code == "speed_limit"


async def test_a_lagging_joint_may_not_exceed_its_own_limit_either(clock):
    # The wrist leads at 2 pi rad/s; the base, travelling 0.6 of it, would need 1.2 pi > pi.
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS)
        target[3] += 1.0
        target[0] += 0.6
        with pytest.raises(DriverCommandError) as info:
            await arm.move_joints(target, 2 * math.pi)
        assert info.value.code == "speed_limit"


async def test_a_joint_move_runs_every_joint_within_its_speed_limit(clock):
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS) + np.array([1.0, 0.5, -0.5, 1.0, 1.0, 2.0])
        start = clock.now()
        samples = await sample_joints(arm, clock, arm.move_joints(target, math.pi))
        assert clock.now() - start == pytest.approx(2.0 / math.pi, abs=0.011)
        assert np.all(peak_joint_speed(samples) <= SPEED_LIMITS + 1e-9)
        np.testing.assert_allclose(arm.joints, target)


async def test_a_straight_line_move_keeps_the_tool_on_the_line(clock):
    async with MockArm(clock=clock) as arm:
        start = arm.base_T_tool
        target = start.copy()
        target[:3, 3] += [0.1, 0.05, -0.05]
        samples = await sample_joints(arm, clock, arm.move_line(target, 0.25))
        direction = (target[:3, 3] - start[:3, 3]) / np.linalg.norm(target[:3, 3] - start[:3, 3])
        for q in samples[:, 1:]:
            offset = arm.kinematics.forward(q)[:3, 3] - start[:3, 3]
            off_line = offset - (offset @ direction) * direction
            assert np.linalg.norm(off_line) < 1e-4  # 1 mm IK steps, linear in joint space
        np.testing.assert_allclose(arm.base_T_tool, target, atol=1e-6)
        assert np.all(peak_joint_speed(samples) <= SPEED_LIMITS + 1e-9)
        length = np.linalg.norm(target[:3, 3] - start[:3, 3])
        assert samples[-1, 0] - samples[0, 0] == pytest.approx(length / 0.25, abs=0.011)


async def test_arm_refuses_an_unreachable_point_on_the_way_and_does_not_move(clock):
    async with MockArm(clock=clock) as arm:
        start = arm.joints
        target = arm.base_T_tool.copy()
        target[:3, 3] = [0.0, 0.0, 0.15185 + 0.62]  # straight up, beyond the arm's length
        with pytest.raises(DriverCommandError) as info:
            await arm.move_line(target, 0.1)
        assert info.value.code == "unreachable"
        np.testing.assert_array_equal(arm.joints, start)


async def test_arm_refuses_tool_speeds_beyond_its_maximum_and_non_rigid_targets(clock):
    async with MockArm(clock=clock) as arm:
        target = arm.base_T_tool.copy()
        target[0, 3] += 0.01
        with pytest.raises(DriverCommandError) as info:
            await arm.move_line(target, 1.5)
        assert info.value.code == "speed_limit"
        skewed = target.copy()
        skewed[:3, :3] *= 2.0
        with pytest.raises(DriverCommandError) as info:
            await arm.move_line(skewed, 0.1)
        assert info.value.code == "invalid_argument"


async def test_cancelling_a_joint_move_stops_the_arm_where_it_is(clock):
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS)
        target[0] += 1.0
        move = asyncio.create_task(arm.move_joints(target, 0.5))
        await clock.sleep(1.0)
        move.cancel()
        with pytest.raises(asyncio.CancelledError):
            await move
        assert not arm.moving
        here = arm.joints
        assert here[0] == pytest.approx(0.5, abs=1e-6)
        await clock.sleep(2.0)
        np.testing.assert_array_equal(arm.joints, here)


async def test_a_joint_move_longer_than_its_timeout_stops_the_arm(clock):
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS)
        target[0] += 1.0
        with pytest.raises(DriverTimeoutError):
            await arm.move_joints(target, 0.1, timeout=2.0)
        assert not arm.moving
        assert arm.joints[0] == pytest.approx(0.2, abs=1e-6)


async def test_a_protective_stop_halts_the_move_and_blocks_motion_until_cleared(clock):
    async with MockArm(clock=clock) as arm:
        target = np.array(HOME_JOINTS)
        target[0] += 1.0
        move = asyncio.create_task(arm.move_joints(target, 0.5))
        await clock.sleep(0.5)
        arm.inject_protective_stop()
        with pytest.raises(InterlockTripped) as info:
            await move
        assert info.value.code == "protective_stop"
        assert arm.protective_stop and not arm.moving
        with pytest.raises(InterlockTripped):
            await arm.move_joints(target, 0.5)
        await arm.clear_protective_stop()
        await arm.clear_protective_stop()
        assert not arm.protective_stop
        await arm.move_joints(target, 0.5)
        np.testing.assert_allclose(arm.joints, target)
