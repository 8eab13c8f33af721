from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from clutterscope.detectors import Scene, save_scene
from clutterscope.orchestrator.cli import main

# The planner tests' synthetic look-down scenes (tests/ is not a package, so by path).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "planners"))
from planner_cells import IMAGE, SCENE_CENTRE, look_down_scene, pile_with_gap, pixel_of


@pytest.fixture
def scored_scene(tmp_path) -> Path:
    """A look-down scene of a pile with one clear channel, an anomaly at its centre, scored."""
    centre = pixel_of(*SCENE_CENTRE)
    geometry = look_down_scene(pile_with_gap(centre, gap_angle=0.0))
    rng = np.random.default_rng(0)
    rows, cols = IMAGE
    cube = rng.normal(0.3, 0.01, (rows, cols, 8)).astype(np.float32)
    v, u = np.mgrid[0:rows, 0:cols]
    spot = np.hypot(u - centre[0], v - centre[1]) < 8
    cube[spot] += np.linspace(0.0, 0.2, 8, dtype=np.float32)
    rgb = np.clip(cube[:, :, [6, 3, 0]] * 400, 0, 255).astype(np.uint8)
    scene = Scene(
        cube=cube,
        wavelengths=np.linspace(400, 1000, 8),
        valid=geometry.valid,
        rgb=rgb,
        depth=geometry.depth,
        intrinsics=geometry.intrinsics,
        pose=geometry.pose,
    )
    folder = save_scene(scene, tmp_path / "scene")
    assert main(["detect", str(folder), "--out", str(tmp_path / "scored"), "--json"]) == 0
    return tmp_path / "scored"


def test_plan_writes_checked_pushes_for_the_top_targets(scored_scene, capsys):
    capsys.readouterr()
    assert main(["plan", str(scored_scene), "--targets", "2", "--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["planner"] == "radial-push"
    assert 1 <= len(document["plans"]) <= 2
    first = document["plans"][0]
    assert first["status"] == "ok" and first["safe"] and not first["reasons"]
    # Along the clear channel at 0 deg, give or take one candidate step (15 deg): the target
    # is a superpixel near the pile's centre, not the centre itself.
    assert min(first["direction_deg"], 360 - first["direction_deg"]) <= 15.0
    assert first["duration_s"] > 0 and "push" in first["segment_durations_s"]
    assert (scored_scene / "plans" / "plans.png").read_bytes()[:4] == b"\x89PNG"
    written = json.loads((scored_scene / "plans" / "plans.json").read_text())
    assert written["plans"][0]["target"] == first["target"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--planner", "nope"], "unknown planner 'nope'"),
        (["--targets", "0"], "--targets must be at least 1"),
    ],
)
def test_plan_bad_input_is_one_line_and_exit_2(scored_scene, capsys, argv, message):
    capsys.readouterr()
    assert main(["plan", str(scored_scene), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_plan_on_a_folder_detect_did_not_write_is_refused(tmp_path, capsys):
    assert main(["plan", str(tmp_path)]) == 2
    assert "not a folder `clutterscope detect --out` wrote" in capsys.readouterr().err
