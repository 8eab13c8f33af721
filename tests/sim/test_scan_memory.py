from __future__ import annotations

import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest

from clutterscope.sim import PassPlan, PileWorld, write_scan


def peak_bytes_of_scan(world: PileWorld, out: Path, n_passes: int) -> int:
    passes = [PassPlan(x=0.30 + 0.1 * k, y_start=0.05, n_lines=60) for k in range(n_passes)]
    tracemalloc.start()
    try:
        write_scan(world, out, seed=0, passes=passes, reference_lines=20)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow
def test_scan_memory_grows_with_one_pass_not_with_the_run(tmp_path):
    with PileWorld("leaves", seed=3) as world:
        one = peak_bytes_of_scan(world, tmp_path / "one", 1)
        three = peak_bytes_of_scan(world, tmp_path / "three", 3)
    pass_bytes = 60 * 640 * 273 * 2
    print(f"peak traced memory: 1 pass {one / 1e6:.1f} MB, 3 passes {three / 1e6:.1f} MB")
    assert three < one + 0.5 * pass_bytes


def test_scan_writes_a_false_colour_preview_of_every_pass(tmp_path):
    passes = [PassPlan(x=0.40, y_start=0.02, n_lines=40)]
    with PileWorld("blocks", seed=1) as world:
        write_scan(world, tmp_path, seed=1, passes=passes, reference_lines=10)
    preview = cv2.imread(str(tmp_path / "preview" / "pass_0.png"))
    assert preview.shape == (40, 640, 3)
    assert np.ptp(preview) > 50  # objects and mat, not a flat field
