from __future__ import annotations

import numpy as np
import pytest

from clutterscope.perception import SATURATION_COUNT, Calibration, calibrate


def _references(samples: int = 8, bands: int = 5) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    dark_mean = 60.0 + rng.integers(0, 10, (samples, bands))
    white_mean = dark_mean + 2000.0 + rng.integers(0, 200, (samples, bands))
    # Lines that average exactly to the means: +/- 3 counts alternating.
    wiggle = np.array([3.0, -3.0, 3.0, -3.0])[:, None, None]
    return dark_mean + wiggle, white_mean + wiggle


def test_eq1_gives_reflectance_per_pixel_and_band() -> None:
    dark_lines, white_lines = _references()
    dark, white = dark_lines.mean(axis=0), white_lines.mean(axis=0)
    truth = np.linspace(0.05, 0.95, 3 * 8 * 5).reshape(3, 8, 5)
    raw = dark + truth * (white - dark)
    reflectance, valid = calibrate(raw, dark_lines, white_lines)
    assert reflectance.dtype == np.float32
    assert reflectance.shape == (3, 8, 5)
    np.testing.assert_allclose(reflectance, truth, atol=1e-5)
    assert valid.all()


def test_white_reflectance_scales_the_result() -> None:
    dark_lines, white_lines = _references()
    raw = white_lines.mean(axis=0)[None]
    reflectance, _ = calibrate(raw, dark_lines, white_lines, white_reflectance=0.99)
    np.testing.assert_allclose(reflectance, 0.99, atol=1e-5)


def test_saturated_pixels_are_flagged_not_passed_on() -> None:
    dark_lines, white_lines = _references()
    raw = np.full((2, 8, 5), 1000.0)
    raw[0, 3, 2] = SATURATION_COUNT  # one band of one pixel at the ceiling
    _, valid = calibrate(raw, dark_lines, white_lines)
    assert not valid[0, 3]
    assert valid.sum() == 2 * 8 - 1


def test_dead_detector_column_is_flagged_in_every_line() -> None:
    dark_lines, white_lines = _references()
    white_lines = white_lines.copy()
    white_lines[:, 6, 1] = dark_lines[:, 6, 1]  # no response: a dead element
    calibration = Calibration.from_means(dark_lines.mean(axis=0), white_lines.mean(axis=0))
    assert calibration.dead[6, 1] and calibration.dead.sum() == 1
    assert calibration.gain[6, 1] == 0.0
    reflectance, valid = calibrate(np.full((4, 8, 5), 900.0), dark_lines, white_lines)
    assert not valid[:, 6].any()
    assert valid[:, [0, 1, 2, 3, 4, 5, 7]].all()
    assert np.isfinite(reflectance).all()


def test_nan_counts_are_invalid() -> None:
    dark_lines, white_lines = _references()
    raw = np.full((1, 8, 5), 900.0)
    raw[0, 2, 4] = np.nan
    _, valid = calibrate(raw, dark_lines, white_lines)
    assert not valid[0, 2]
    assert valid.sum() == 7


def test_non_finite_references_raise() -> None:
    dark_lines, white_lines = _references()
    dark_lines = dark_lines.copy()
    dark_lines[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        calibrate(np.ones((1, 8, 5)), dark_lines, white_lines)


def test_bil_windows_calibrate_a_column_range() -> None:
    dark_lines, white_lines = _references()
    calibration = Calibration.from_means(dark_lines.mean(axis=0), white_lines.mean(axis=0))
    rng = np.random.default_rng(1)
    raw = rng.integers(100, 3000, (4, 5, 8)).astype(np.uint16)  # BIL: lines, bands, samples
    full = calibration.reflectance(raw)
    part = calibration.reflectance(raw, slice(1, 4), columns=slice(2, 6))
    assert part.shape == (4, 4, 3) and part.flags.c_contiguous
    np.testing.assert_allclose(part, full[:, 2:6, 1:4])
