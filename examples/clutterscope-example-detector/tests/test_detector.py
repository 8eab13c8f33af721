import numpy as np
import pytest
from clutterscope.detectors import NotFittedError
from clutterscope.detectors.testing import check_detector, make_planted_scene

from clutterscope_example_detector import SpectralAngleDetector


@pytest.mark.parametrize("reference", ["mean", "median"])
def test_spectral_angle_keeps_the_detector_contract(reference):
    check_detector(SpectralAngleDetector, {"reference": reference})


def test_score_before_fit_raises_not_fitted_error():
    scene, _ = make_planted_scene()
    with pytest.raises(NotFittedError):
        SpectralAngleDetector().score(scene)


def test_scores_do_not_depend_on_brightness_or_chunk_size():
    scene, _ = make_planted_scene()
    scores = SpectralAngleDetector(chunk_pixels=7).fit(scene).score(scene)
    brighter = type(scene)(cube=scene.cube * 3, wavelengths=scene.wavelengths, valid=scene.valid)
    again = SpectralAngleDetector().fit(brighter).score(brighter)
    np.testing.assert_allclose(again, scores, rtol=1e-5, atol=1e-6)


def test_median_of_a_sample_is_seeded_by_random_state():
    scene, _ = make_planted_scene()
    first = SpectralAngleDetector(reference="median", max_pixels=50, random_state=1).fit(scene)
    second = SpectralAngleDetector(reference="median", max_pixels=50, random_state=1).fit(scene)
    np.testing.assert_array_equal(first.reference_, second.reference_)


def test_unknown_reference_is_rejected():
    scene, _ = make_planted_scene()
    with pytest.raises(ValueError, match="reference"):
        SpectralAngleDetector(reference="mode").fit(scene)
