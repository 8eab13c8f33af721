"""Known answers of the radial push planner: directions, volumes, refusals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from planner_cells import (
    GSD,
    IMAGE,
    cell_model,
    look_down_scene,
    pile_with_gap,
    pixel_of,
    target_at,
)

from clutterscope.drivers._sim_cell import CellGeometry
from clutterscope.planners import CellModel, PlanStatus, RadialPushPlanner


@pytest.fixture(scope="module")
def cell() -> CellModel:
    return cell_model()


def test_the_planner_stores_its_parameters_verbatim() -> None:
    planner = RadialPushPlanner(n_directions=12, push_length=0.08)
    assert RadialPushPlanner.name == "radial-push"
    assert (planner.n_directions, planner.push_length, planner.clearance) == (12, 0.08, 0.01)


def test_the_cell_model_places_the_base_like_the_simulated_cell(cell: CellModel) -> None:
    geometry = CellGeometry()
    for rail in (0.0, 0.3, 0.5, 1.0):
        np.testing.assert_allclose(cell.world_T_base(rail), geometry.world_T_base(rail), atol=1e-12)


@pytest.mark.parametrize("gap_degrees", [0.0, 90.0, 135.0, 270.0])
def test_the_chosen_direction_is_the_one_clear_gap(cell: CellModel, gap_degrees: float) -> None:
    centre = pixel_of(0.33, 0.0)
    heights = pile_with_gap(centre, math.radians(gap_degrees))
    (plan,) = RadialPushPlanner().plan(look_down_scene(heights), None, [target_at(*centre)], cell)
    assert math.isclose(math.degrees(plan.direction), gap_degrees, abs_tol=1e-9)
    assert plan.volume == pytest.approx(float(np.min(plan.candidate_volumes)))
    assert plan.candidate_volumes.shape == (24,)


def test_the_push_starts_in_open_space_behind_the_target(cell: CellModel) -> None:
    centre = pixel_of(0.33, 0.0)
    heights = pile_with_gap(centre, 0.0, radius=0.06)
    (plan,) = RadialPushPlanner().plan(look_down_scene(heights), None, [target_at(*centre)], cell)
    assert plan.ok, plan.reasons
    assert plan.start_world is not None and plan.end_world is not None
    # The pile's rear edge is 6 cm behind the centre; the 1.5 cm footprint clears it.
    assert 0.33 - plan.start_world[0] == pytest.approx(0.075, abs=2 * GSD)
    assert plan.end_world[0] - 0.33 == pytest.approx(0.10, abs=GSD)
    assert plan.start_world[2] == pytest.approx(cell.table_height + 0.01)


def test_the_volume_of_a_box_matches_the_analytic_volume(cell: CellModel) -> None:
    rows, cols = IMAGE
    centre = pixel_of(0.33, 0.0)
    v, u = np.mgrid[0:rows, 0:cols].astype(float)
    x = 0.33 + (u - centre[0]) * GSD
    y = -(v - centre[1]) * GSD
    height, length = 0.03, 0.05
    box = (x >= 0.35) & (x < 0.35 + length) & (np.abs(y) < 0.05)
    heights = np.where(box, height, 0.0)
    planner = RadialPushPlanner(gripper_width=0.02)
    (plan,) = planner.plan(look_down_scene(heights), None, [target_at(*centre)], cell)
    assert plan.candidate_volumes[0] == pytest.approx(length * 0.02 * height, rel=0.03)
    assert plan.candidate_volumes[12] < 1e-4 * plan.candidate_volumes[0]  # float32 depth


def test_a_target_out_of_reach_of_the_arm_is_refused_not_approximated(cell: CellModel) -> None:
    centre = pixel_of(0.60, 0.0)
    (plan,) = RadialPushPlanner().plan(
        look_down_scene(np.zeros(IMAGE)), None, [target_at(*centre)], cell
    )
    assert plan.status is PlanStatus.OUT_OF_REACH
    assert plan.trajectory is None
    assert "out of reach" in plan.reasons[0]


def test_a_target_beyond_the_rail_travel_is_refused(cell: CellModel) -> None:
    centre_xy = (0.35, 0.9)
    centre = pixel_of(*centre_xy, centre=centre_xy)
    (plan,) = RadialPushPlanner().plan(
        look_down_scene(np.zeros(IMAGE), centre=centre_xy), None, [target_at(*centre)], cell
    )
    assert plan.status is PlanStatus.OUT_OF_REACH
    assert plan.rail_position == cell.rail_limits[0]
    assert "end of its travel" in plan.reasons[0]


def test_a_target_off_to_the_side_is_reached_by_moving_the_rail(cell: CellModel) -> None:
    centre_xy = (0.33, -0.35)
    centre = pixel_of(*centre_xy, centre=centre_xy)
    heights = pile_with_gap(centre, 0.0)
    (plan,) = RadialPushPlanner().plan(
        look_down_scene(heights, centre=centre_xy), None, [target_at(*centre)], cell
    )
    assert plan.ok, plan.reasons
    assert plan.rail_position == pytest.approx(0.85, abs=0.01)
    assert plan.trajectory is not None
    assert plan.trajectory.joints[-1, 0] == pytest.approx(cell.current_rail)


def test_a_target_buried_in_clutter_has_no_open_space(cell: CellModel) -> None:
    centre = pixel_of(0.33, 0.0)
    (plan,) = RadialPushPlanner().plan(
        look_down_scene(np.full(IMAGE, 0.03)), None, [target_at(*centre)], cell
    )
    assert plan.status is PlanStatus.NO_OPEN_SPACE
    assert plan.trajectory is None


def test_scores_of_the_wrong_shape_are_rejected(cell: CellModel) -> None:
    centre = pixel_of(0.33, 0.0)
    with pytest.raises(ValueError, match="scores"):
        RadialPushPlanner().plan(
            look_down_scene(np.zeros(IMAGE)), np.zeros((3, 3)), [target_at(*centre)], cell
        )
