from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import spectral

from clutterscope.detectors import (
    NotFittedError,
    RXDetector,
    Scene,
    SceneError,
    detection_metrics,
    load_scene,
)
from clutterscope.detectors.testing import check_detector, make_planted_scene

# Published global-RX AUCs (../shared/data/hsi-anomaly/SOURCES.md), file -> AUC of ROC.
PUBLISHED_RX = {
    "jiojio0505__OT-AD/abu-airport-1.mat": 0.8221,
    "jiojio0505__OT-AD/abu-airport-2.mat": 0.8404,
    "jiojio0505__OT-AD/abu-urban-1.mat": 0.9907,
    "jiojio0505__OT-AD/abu-beach-1.mat": 0.9807,
    "jiojio0505__OT-AD/abu-urban-2.mat": 0.9946,
    "jiojio0505__OT-AD/abu-urban-4.mat": 0.9887,
    "jiojio0505__OT-AD/abu-urban-5.mat": 0.9692,
    "jiojio0505__OT-AD/abu-beach-3.mat": 0.9999,
    "xdjiangkai__LREN/sandiego_plane.mat": 0.9403,
    # Figures the source re-ran itself, for the files without a published match.
    "jiojio0505__OT-AD/hydice.mat": 0.9932,
    "xdjiangkai__LREN/HYDICE_data.mat": 0.9763,
    "jiojio0505__OT-AD/sandiego.mat": 0.8885,
    "jiojio0505__OT-AD/abu-airport-3.mat": 0.9288,
    "xdjiangkai__LREN/abu-beach-4.mat": 0.9887,
    "xdjiangkai__LREN/abu-urban-2.mat": 0.9952,
}


def textbook_rx(scene: Scene) -> np.ndarray:
    """Mean and covariance over the valid pixels in float64, then the Mahalanobis distance."""
    pixels = scene.cube[scene.valid].astype(np.float64)
    mean = pixels.mean(axis=0)
    centred = pixels - mean
    covariance = centred.T @ centred / len(pixels)
    inverse = np.linalg.pinv(covariance)
    scores = np.full(scene.valid.shape, np.nan)
    scores[scene.valid] = ((centred @ inverse) * centred).sum(axis=1)
    return scores


def relative_error(scores: np.ndarray, reference: np.ndarray) -> float:
    return float(np.nanmax(np.abs(scores - reference)) / np.nanmax(reference))


def random_scene(seed: int, shape=(60, 50, 40), *, offset: float = 0.0) -> Scene:
    rng = np.random.default_rng(seed)
    mixing = rng.normal(size=(shape[2], shape[2]))
    cube = rng.standard_normal(shape) @ mixing.T + offset
    valid = rng.random(shape[:2]) > 0.1
    return Scene(
        cube=cube.astype(np.float32),
        wavelengths=np.linspace(400, 1000, shape[2]),
        valid=valid,
    )


def test_rx_keeps_the_detector_contract():
    check_detector(RXDetector)


@pytest.mark.parametrize("precision", ["auto", "float32", "float64"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rx_equals_the_textbook_float64_computation(seed, precision):
    scene = random_scene(seed, offset=100.0)
    scores = RXDetector(precision=precision, chunk_pixels=257).fit(scene).score(scene)
    assert relative_error(scores, textbook_rx(scene)) < 1e-4


def test_rx_scores_do_not_depend_on_chunking_or_workers():
    scene = random_scene(3)
    reference = RXDetector(chunk_pixels=10_000, workers=1).fit(scene).score(scene)
    for chunk_pixels, workers in [(1, 1), (97, 2), (1000, 3)]:
        scores = RXDetector(chunk_pixels=chunk_pixels, workers=workers).fit(scene).score(scene)
        assert relative_error(scores, reference) < 5e-5  # float32 rounding differs by chunk


def test_rx_is_nan_exactly_outside_valid():
    scene = random_scene(4)
    scores = RXDetector().fit(scene).score(scene)
    assert np.isnan(scores[~scene.valid]).all()
    assert np.isfinite(scores[scene.valid]).all()


def test_rx_agrees_with_spectral_python():
    rng = np.random.default_rng(5)
    cube = (rng.standard_normal((80, 64, 48)) @ rng.normal(size=(48, 48))).astype(np.float32)
    scene = Scene(cube=cube, wavelengths=np.linspace(400, 1000, 48), valid=np.ones((80, 64), bool))
    ours = RXDetector().fit(scene).score(scene)
    spy = spectral.rx(cube)
    assert relative_error(ours, spy) < 1e-3


def test_rx_with_a_singular_covariance_matches_the_pseudo_inverse():
    rng = np.random.default_rng(6)
    base = rng.standard_normal((30, 30, 10))
    cube = np.concatenate([base, base[:, :, :3]], axis=2).astype(np.float32)  # repeated bands
    scene = Scene(cube=cube, wavelengths=np.linspace(400, 1000, 13), valid=np.ones((30, 30), bool))
    detector = RXDetector().fit(scene)
    assert not detector.triangular_
    assert relative_error(detector.score(scene), textbook_rx(scene)) < 1e-4


def test_rx_with_fewer_pixels_than_bands_matches_the_pseudo_inverse():
    scene = random_scene(7, shape=(4, 5, 40))
    assert relative_error(RXDetector().fit(scene).score(scene), textbook_rx(scene)) < 1e-4


def test_rx_score_before_fit_raises_not_fitted():
    scene, _ = make_planted_scene()
    with pytest.raises(NotFittedError):
        RXDetector().score(scene)


def test_rx_refuses_a_scene_with_other_bands():
    detector = RXDetector().fit(random_scene(8))
    with pytest.raises(SceneError, match="bands"):
        detector.score(random_scene(8, shape=(10, 10, 12)))


def test_rx_refuses_a_scene_with_one_valid_pixel():
    scene = random_scene(9, shape=(3, 3, 4))
    valid = np.zeros((3, 3), bool)
    valid[1, 1] = True
    lonely = Scene(cube=scene.cube, wavelengths=scene.wavelengths, valid=valid)
    with pytest.raises(SceneError, match="two valid pixels"):
        RXDetector().fit(lonely)


@pytest.mark.parametrize("bad", [{"chunk_pixels": 0}, {"precision": "half"}, {"workers": 0}])
def test_rx_rejects_bad_parameters(bad):
    with pytest.raises(ValueError):
        RXDetector(**bad).fit(random_scene(10))


@pytest.mark.data
@pytest.mark.parametrize("name", sorted(PUBLISHED_RX))
def test_rx_reproduces_published_auc_on_benchmark_scene(hsi_anomaly_dir: Path, name: str):
    loaded = load_scene(hsi_anomaly_dir / name)
    scores = RXDetector().fit(loaded.scene).score(loaded.scene)
    assert relative_error(scores, textbook_rx(loaded.scene)) < 1e-4
    assert loaded.truth is not None
    auc = detection_metrics(scores, loaded.truth).auc_roc
    assert abs(auc - PUBLISHED_RX[name]) < 1e-3, f"{name}: AUC {auc:.4f}"
