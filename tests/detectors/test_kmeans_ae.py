from __future__ import annotations

import numpy as np
import pytest

from clutterscope.detectors import KMeansAutoencoderDetector, SceneError, detection_metrics
from clutterscope.detectors.testing import check_detector, make_planted_scene


@pytest.fixture(scope="module")
def planted():
    return make_planted_scene(seed=1)


def test_kmeans_ae_keeps_the_detector_contract():
    check_detector(KMeansAutoencoderDetector)


def test_kmeans_ae_ablation_keeps_the_detector_contract():
    check_detector(KMeansAutoencoderDetector, {"training": "all"}, min_auc=0.8)


def test_stage_one_keeps_planted_anomalies_out_of_the_training_set(planted):
    scene, truth = planted
    detector = KMeansAutoencoderDetector().fit(scene)
    stages = detector.stages_
    assert set(stages) == {"mnf", "kmeans_labels", "superpixels", "pure_mask"}
    assert stages["mnf"].shape == (48, 40, 3)
    assert stages["kmeans_labels"].shape == (48, 40)
    pure = stages["pure_mask"]
    assert not pure[~scene.valid].any()
    # Most of the scene trains the autoencoder, and the anomalies far less than their share.
    share_of_scene = pure[scene.valid].mean()
    share_of_anomalies = (pure & truth).sum() / truth.sum()
    assert share_of_scene > 0.5
    assert share_of_anomalies < 0.5 * share_of_scene


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_stage_detector_finds_planted_anomalies(seed):
    scene, truth = make_planted_scene(seed=seed)
    scores = KMeansAutoencoderDetector().fit(scene).score(scene)
    assert detection_metrics(scores, truth).auc_roc >= 0.95


def test_saved_model_is_reused_without_training(planted, tmp_path):
    scene, _ = planted
    path = tmp_path / "model.pt"
    first = KMeansAutoencoderDetector(model=str(path)).fit(scene)
    assert path.is_file() and first.training_report_ is not None
    second = KMeansAutoencoderDetector(model=str(path)).fit(scene)
    assert second.training_report_ is None
    np.testing.assert_allclose(second.score(scene), first.score(scene), rtol=1e-6, equal_nan=True)


def test_a_model_for_other_bands_is_refused(planted, tmp_path):
    scene, _ = planted
    path = tmp_path / "model.pt"
    KMeansAutoencoderDetector(model=str(path)).fit(scene)
    other, _ = make_planted_scene(bands=20)
    with pytest.raises(SceneError, match="32 bands"):
        KMeansAutoencoderDetector(model=str(path)).fit(other)


def test_a_file_that_is_not_a_model_is_refused(planted, tmp_path):
    scene, _ = planted
    path = tmp_path / "model.pt"
    path.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a readable autoencoder model"):
        KMeansAutoencoderDetector(model=str(path)).fit(scene)


@pytest.mark.parametrize(
    "bad",
    [{"training": "some"}, {"purity_weight": 0.0}, {"n_clusters": 1}, {"latent": 0}],
)
def test_kmeans_ae_rejects_bad_parameters(planted, bad):
    with pytest.raises(ValueError):
        KMeansAutoencoderDetector(**bad).fit(planted[0])
