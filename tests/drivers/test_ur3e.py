"""UR3e kinematics: the DH model, forward kinematics and IK with an explicit status."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from clutterscope.drivers import POSITION_LIMITS, IkStatus, Ur3eKinematics, _ur3e
from clutterscope.drivers._ur3e import RAIL_TRAVEL, dh_forward
from clutterscope.drivers.mock import HOME_JOINTS


def random_joints(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.uniform(-math.pi, math.pi, (n, 6))
    q[:, 2] = rng.uniform(-2.8, 2.8, n)  # keep clear of the elbow limit
    return q


def test_pinocchio_model_matches_the_dh_product_over_random_joints():
    kinematics = Ur3eKinematics()
    for q in random_joints(np.random.default_rng(1), 50):
        np.testing.assert_allclose(kinematics.forward(q), dh_forward(q), atol=1e-12)


def test_model_carries_the_ur3e_limits():
    model = Ur3eKinematics().model
    np.testing.assert_allclose(model.upperPositionLimit, POSITION_LIMITS)
    np.testing.assert_allclose(model.velocityLimit, np.radians([180, 180, 180, 360, 360, 360]))
    assert model.upperPositionLimit[2] == pytest.approx(math.pi)


def test_zero_joints_put_the_flange_where_the_dh_table_says():
    # All joints at zero: the arm stretched along -x, wrist offsets along y and z.
    pose = Ur3eKinematics().forward(np.zeros(6))
    np.testing.assert_allclose(
        pose[:3, 3], [-0.24355 - 0.2132, -(0.13105 + 0.0921), 0.15185 - 0.08535], atol=1e-12
    )


def test_fk_of_ik_solutions_reproduces_random_reachable_poses():
    kinematics = Ur3eKinematics()
    rng = np.random.default_rng(2)
    for q in random_joints(rng, 100):
        target = kinematics.forward(q)
        result = kinematics.inverse(target, q + rng.normal(0.0, 0.2, 6))
        assert result.status is IkStatus.CONVERGED, result
        reached = kinematics.forward(result.q)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-6
        assert np.linalg.norm(pin.log3(reached[:3, :3].T @ target[:3, :3])) < 1e-6
        assert kinematics.within_limits(result.q)


@pytest.mark.parametrize("analytic", [True, False], ids=["analytic-seeds", "local-only"])
def test_ik_from_the_home_pose_solves_random_reachable_poses(monkeypatch, analytic):
    if analytic and _ur3e._analytic_solver() is None:
        pytest.skip("ur-analytic-ik is not installed")
    if not analytic:
        monkeypatch.setattr(_ur3e, "_analytic_solver", lambda: None)
    kinematics = Ur3eKinematics()
    solved = 0
    for q in random_joints(np.random.default_rng(3), 100):
        target = kinematics.forward(q)
        result = kinematics.inverse(target, np.array(HOME_JOINTS))
        if result.ok:
            solved += 1
            np.testing.assert_allclose(kinematics.forward(result.q), target, atol=1e-6)
        else:
            assert result.status is IkStatus.NOT_CONVERGED
    # Closed-form seeds solve every pose; a local search from one far seed misses some
    # (about a quarter of far seeds, measured), and says so instead of returning an approximation.
    assert solved == 100 if analytic else solved >= 70


def test_a_pose_0_8_m_from_the_base_is_refused_as_out_of_reach():
    target = np.eye(4)
    target[:3, 3] = [0.8, 0.0, 0.0]
    result = Ur3eKinematics().inverse(target, np.array(HOME_JOINTS))
    assert result.status is IkStatus.OUT_OF_REACH
    assert not result.ok


def test_a_target_inside_the_bound_but_unreachable_reports_non_convergence():
    # 0.62 m straight up from the shoulder is inside the coarse bound but beyond the arm.
    target = np.eye(4)
    target[:3, 3] = [0.0, 0.0, 0.15185 + 0.62]
    kinematics = Ur3eKinematics(max_iterations=50)
    result = kinematics.inverse(target, np.array(HOME_JOINTS))
    assert result.status is IkStatus.NOT_CONVERGED
    assert result.position_error > 1e-3


def test_ik_on_the_rail_model_uses_the_rail_joint():
    kinematics = Ur3eKinematics(with_rail=True)
    assert kinematics.nq == 7
    np.testing.assert_allclose(kinematics.lower[0], RAIL_TRAVEL[0])
    np.testing.assert_allclose(kinematics.upper[0], RAIL_TRAVEL[1])
    rng = np.random.default_rng(4)
    for q in random_joints(rng, 30):
        q7 = np.r_[rng.uniform(0.1, 0.9), q]
        target = kinematics.forward(q7)
        np.testing.assert_allclose(target[1, 3] - q7[0], dh_forward(q)[1, 3], atol=1e-12)
        result = kinematics.inverse(target, q7 + rng.normal(0.0, 0.1, 7))
        assert result.ok, result
        np.testing.assert_allclose(kinematics.forward(result.q), target, atol=1e-6)


def test_ik_without_the_analytic_solver_starts_from_the_callers_seed(monkeypatch):
    monkeypatch.setattr(_ur3e, "_analytic_solver", lambda: None)
    kinematics = Ur3eKinematics()
    rng = np.random.default_rng(5)
    for q in random_joints(rng, 30):
        target = kinematics.forward(q)
        result = kinematics.inverse(target, q + rng.normal(0.0, 0.2, 6))
        assert result.ok, result
        np.testing.assert_allclose(kinematics.forward(result.q), target, atol=1e-6)


def test_ik_with_the_analytic_solver_picks_the_branch_nearest_the_seed():
    if _ur3e._analytic_solver() is None:
        pytest.skip("ur-analytic-ik is not installed")
    kinematics = Ur3eKinematics()
    q = np.array([0.3, -1.2, 1.4, -1.5, -1.4, 0.4])
    result = kinematics.inverse(kinematics.forward(q), q + 0.3)
    assert result.ok
    np.testing.assert_allclose(result.q, q, atol=1e-7)
