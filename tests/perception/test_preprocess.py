from __future__ import annotations

import numpy as np
import pytest

from clutterscope.perception import (
    Enhancement,
    enhance,
    rgb_band_indices,
    to_grey,
    to_uint8,
)


def test_band_indices_are_nearest_to_the_papers_wavelengths() -> None:
    wavelengths = np.linspace(400.0, 1000.0, 273)
    r, g, b = rgb_band_indices(wavelengths)
    for index, target in ((r, 707.48), (g, 537.04), (b, 477.27)):
        assert abs(wavelengths[index] - target) <= (wavelengths[1] - wavelengths[0]) / 2


def test_grey_is_the_channel_average() -> None:
    rgb = np.array([[[0.3, 0.6, 0.9]]], dtype=np.float32)
    np.testing.assert_allclose(to_grey(rgb), [[0.6]])


def test_to_uint8_stretches_inside_the_mask() -> None:
    image = np.linspace(0.0, 1.0, 100, dtype=np.float32).reshape(10, 10)
    mask = image < 0.5
    out = to_uint8(image, mask)
    assert out.dtype == np.uint8 and out.shape == (10, 10)
    assert out[~mask].min() == 255  # above the masked range: clipped


def test_enhance_keeps_shape_and_dtype_and_adds_local_contrast() -> None:
    rng = np.random.default_rng(0)
    base = np.full((120, 160), 100, np.uint8)
    base[40:80, 50:110] = 120
    noisy = np.clip(base + rng.normal(0, 4, base.shape), 0, 255).astype(np.uint8)
    out = enhance(noisy)
    assert out.shape == noisy.shape and out.dtype == np.uint8
    # The faint box stays distinct, and stands out of the noise better than before.
    inside, outside = out[50:70, 60:100], out[5:30, 5:40]
    before = (noisy[50:70, 60:100].mean() - noisy[5:30, 5:40].mean()) / noisy[5:30, 5:40].std()
    after = (inside.mean() - outside.mean()) / max(outside.std(), 1e-3)
    assert inside.mean() - outside.mean() > 15
    assert after > before


def test_enhance_steps_can_be_switched_off() -> None:
    image = np.random.default_rng(1).integers(0, 255, (32, 32)).astype(np.uint8)
    same = enhance(image, Enhancement(nlm_h=0, kappa=0, clahe_clip=0))
    np.testing.assert_array_equal(same, image)


def test_enhance_rejects_float_images() -> None:
    with pytest.raises(ValueError, match="uint8"):
        enhance(np.zeros((4, 4), np.float32))  # type: ignore[arg-type]
