"""Conformance checks and synthetic scenes for detector authors (and clutterscope's own tests).

Use it from a plugin's test suite::

    from clutterscope.detectors.testing import check_detector

    def test_my_detector_conforms():
        check_detector(MyDetector)

`check_detector` raises `AssertionError` with a message saying which rule of the detector
contract (docs/architecture.md, "Contracts"; docs/plugins.md, section 3) was broken.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from clutterscope.core import Scene

from ._base import Detector
from ._metrics import detection_metrics

__all__ = ["check_detector", "make_planted_scene"]


def make_planted_scene(
    *,
    height: int = 48,
    width: int = 40,
    bands: int = 32,
    n_anomalies: int = 4,
    anomaly_size: int = 3,
    invalid_border: int = 2,
    seed: int = 0,
) -> tuple[Scene, npt.NDArray[np.bool_]]:
    """A seeded cube of two background materials with square anomalies of a third planted in.

    The background is a smooth mixture of two spectra plus noise; anomalies carry a spectrum
    with a different shape, not just a different brightness. A border of `invalid_border`
    pixels is marked invalid (and holds NaN), so detectors must respect `valid`.

    Returns:
        The scene and its (H, W) bool ground-truth anomaly mask.
    """
    rng = np.random.default_rng(seed)
    wavelengths = np.linspace(400.0, 1000.0, bands)
    x = (wavelengths - 400.0) / 600.0
    soil = 0.15 + 0.25 * x
    leaf = 0.05 + 0.45 / (1.0 + np.exp(-(wavelengths - 715.0) / 15.0))
    plastic = 0.35 + 0.15 * np.sin(6.0 * x) ** 2
    yy, xx = np.mgrid[0:height, 0:width]
    mix = 0.5 + 0.4 * np.sin(xx / 7.0) * np.cos(yy / 9.0)
    cube = mix[..., None] * leaf + (1.0 - mix[..., None]) * soil
    truth = np.zeros((height, width), dtype=bool)
    margin = invalid_border + 1
    for _ in range(n_anomalies):
        row = int(rng.integers(margin, height - margin - anomaly_size))
        col = int(rng.integers(margin, width - margin - anomaly_size))
        truth[row : row + anomaly_size, col : col + anomaly_size] = True
    cube[truth] = 0.3 * cube[truth] + 0.7 * plastic
    cube = cube + rng.normal(0.0, 0.01, size=cube.shape)
    valid = np.ones((height, width), dtype=bool)
    if invalid_border:
        valid[:invalid_border] = valid[-invalid_border:] = False
        valid[:, :invalid_border] = valid[:, -invalid_border:] = False
    cube[~valid] = np.nan
    scene = Scene(
        cube=cube.astype(np.float32),
        wavelengths=wavelengths,
        valid=valid,
        rgb=_false_colour(cube, valid),
        name=f"planted-{seed}",
    )
    return scene, truth & valid


def check_detector(
    detector_class: type, params: dict[str, Any] | None = None, *, min_auc: float = 0.9
) -> None:
    """Assert that `detector_class` keeps the detector contract.

    Checks: a lower-case `name`; construction from keyword parameters alone; `fit` returns
    self; scoring before fitting raises; `score` returns an (H, W) float32 map, NaN exactly
    outside `valid` and finite inside; the scene is not modified; a refit on the same scene
    gives the same scores (seeded); and planted anomalies score above the background
    (AUC of ROC >= `min_auc`).

    Raises:
        AssertionError: Naming the rule that was broken.
    """
    params = dict(params or {})
    name = getattr(detector_class, "name", None)
    assert isinstance(name, str) and name and name == name.lower(), (
        f"{detector_class.__qualname__}.name must be a non-empty lower-case string, got {name!r}"
    )
    scene, truth = make_planted_scene()
    scene.cube.flags.writeable = False  # a detector must not modify the scene it is given
    detector = detector_class(**params)
    assert isinstance(detector, Detector), f"{name}: instances need fit(scene) and score(scene)"
    try:
        detector.score(scene)
    except Exception:
        pass
    else:
        raise AssertionError(f"{name}: score(scene) before fit(scene) must raise NotFittedError")
    fitted = detector.fit(scene)
    assert fitted is detector, f"{name}: fit(scene) must return self"
    scores = detector.score(scene)
    assert isinstance(scores, np.ndarray), f"{name}: score must return a numpy array"
    assert scores.shape == scene.shape[:2], (
        f"{name}: score must return shape {scene.shape[:2]}, got {scores.shape}"
    )
    assert scores.dtype == np.float32, f"{name}: score must return float32, got {scores.dtype}"
    assert np.isnan(scores[~scene.valid]).all(), f"{name}: scores outside valid must be NaN"
    assert np.isfinite(scores[scene.valid]).all(), f"{name}: scores inside valid must be finite"
    again = detector_class(**params).fit(scene).score(scene)
    assert np.allclose(again, scores, equal_nan=True, rtol=1e-5, atol=1e-6), (
        f"{name}: two fits with the same parameters gave different scores; seed your randomness"
    )
    auc = detection_metrics(scores, truth).auc_roc
    assert auc >= min_auc, f"{name}: planted anomalies scored AUC {auc:.3f} < {min_auc}"


def _false_colour(cube: npt.NDArray[np.floating], valid: npt.NDArray[np.bool_]) -> Any:
    bands = cube.shape[2]
    picks = [int(bands * f) for f in (0.75, 0.45, 0.15)]
    rgb = np.nan_to_num(cube[:, :, picks])
    top = float(np.percentile(rgb[valid], 99)) or 1.0
    return np.clip(rgb / top * 255.0, 0, 255).astype(np.uint8)
