"""Offline detection: run a detector plugin on scenes from disk and measure it.

These are the library functions behind `clutterscope detect` and `clutterscope evaluate`; they
take parsed arguments, return results, and raise `UserError` for anything the user can fix.
Output folders are written atomically: files are staged in a hidden folder beside the target
and moved in only once everything succeeded, so a failure leaves nothing half-written.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from clutterscope.detectors import (
    LoadedScene,
    SceneError,
    colour_image,
    detection_metrics,
    detector_parameters,
    find_scenes,
    load_scene,
    load_truth,
    prioritise,
    superpixels,
)
from clutterscope.plugins import PluginError, PluginRegistry

from ..common import UserError
from ._figures import save_heatmap, save_priorities, save_stage_figures

_T = TypeVar("_T")

__all__ = [
    "DetectResult",
    "EvaluateResult",
    "build_detector",
    "detect",
    "evaluate",
    "parse_params",
    "staged_output",
]


@dataclass(frozen=True)
class DetectResult:
    """One detector run on one scene.

    Attributes:
        detector: The detector's name.
        scene: Where the scene came from.
        shape: (H, W, B) of the cube.
        seconds: Wall time of fit plus score.
        auc_roc: AUC of ROC against the ground truth, or None without truth.
        auc_pr: Average precision against the ground truth, or None without truth.
        scores_path: Where `scores.npy` was written, or None when nothing was written.
        heatmap_path: Where the heatmap PNG was written, or None.
        params: The parameters the detector was built with.
        targets: The top-k push targets (docs/method.md, "Superpixel priorities and
            targets"), when outputs were written.
        figures: Stage and priority figures written, by name.
    """

    detector: str
    scene: Path
    shape: tuple[int, int, int]
    seconds: float
    auc_roc: float | None
    auc_pr: float | None
    scores_path: Path | None
    heatmap_path: Path | None
    params: dict[str, Any]
    targets: list[dict[str, Any]] = field(default_factory=list)
    figures: dict[str, Path] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The JSON object `clutterscope detect --json` prints."""
        return {
            "detector": self.detector,
            "scene": str(self.scene.absolute()),
            "shape": list(self.shape),
            "seconds": round(self.seconds, 6),
            "auc_roc": self.auc_roc,
            "auc_pr": self.auc_pr,
            "scores": str(self.scores_path) if self.scores_path else None,
            "heatmap": str(self.heatmap_path) if self.heatmap_path else None,
            "params": self.params,
            "targets": self.targets,
            "figures": {name: str(path) for name, path in self.figures.items()},
        }


@dataclass(frozen=True)
class EvaluateResult:
    """A detector over many scenes: per-scene results and the means over scenes with truth."""

    detector: str
    scenes: list[DetectResult]
    skipped: list[tuple[Path, str]]

    @property
    def mean_auc_roc(self) -> float | None:
        """Mean AUC of ROC over the scenes with ground truth."""
        return _mean([r.auc_roc for r in self.scenes])

    @property
    def mean_auc_pr(self) -> float | None:
        """Mean average precision over the scenes with ground truth."""
        return _mean([r.auc_pr for r in self.scenes])

    def to_dict(self) -> dict[str, Any]:
        """The JSON object `clutterscope evaluate --json` prints."""
        return {
            "detector": self.detector,
            "scenes": [r.to_dict() for r in self.scenes],
            "skipped": [{"scene": str(p), "reason": why} for p, why in self.skipped],
            "mean": {"auc_roc": self.mean_auc_roc, "auc_pr": self.mean_auc_pr},
        }


def parse_params(pairs: Sequence[str]) -> dict[str, Any]:
    """Parse `KEY=VALUE` strings; values are JSON where they parse as JSON, else strings.

    Raises:
        UserError: For an item without `=` or with an empty key.
    """
    params: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UserError(f"--param {pair!r}: expected KEY=VALUE")
        try:
            params[key] = json.loads(raw)
        except ValueError:
            params[key] = raw
    return params


def build_detector(registry: PluginRegistry, name: str, params: dict[str, Any]) -> Any:
    """Instantiate detector `name` with `params`, checking the names against its signature.

    Raises:
        UserError: Unknown detector, unknown parameter, or a value the detector rejects.
    """
    try:
        detector_class = registry.detector(name)
    except PluginError as exc:
        raise UserError(str(exc)) from exc
    accepted = detector_parameters(detector_class)
    if accepted is not None:
        unknown = sorted(set(params) - set(accepted))
        if unknown:
            known = ", ".join(sorted(accepted)) or "none"
            raise UserError(
                f"detector {name!r} has no parameter {', '.join(map(repr, unknown))}; "
                f"its parameters are: {known}"
            )
    try:
        return detector_class(**params)
    except (TypeError, ValueError) as exc:
        raise UserError(f"detector {name!r} rejected its parameters: {exc}") from exc


def detect(
    registry: PluginRegistry,
    path: Path,
    *,
    detector: str = "rx",
    params: dict[str, Any] | None = None,
    truth_path: Path | None = None,
    out_dir: Path | None = None,
    loaded: LoadedScene | None = None,
    targets: int = 3,
) -> DetectResult:
    """Load a scene, fit and score a detector, measure it, and write scores and a heatmap.

    Args:
        registry: Where detector names are looked up.
        path: The scene (ENVI header, `.mat`, `.npy` or scene folder).
        detector: Detector name.
        params: Detector parameters.
        truth_path: Ground-truth mask; overrides truth carried by the scene itself.
        out_dir: Folder for `scores.npy`, `heatmap.png` and `result.json`; None writes nothing.
        loaded: The scene, if the caller has already loaded it from `path`.
        targets: How many push targets to choose (top-k superpixels by priority).

    Raises:
        UserError: For any problem with the inputs; nothing is written then.
    """
    params = dict(params or {})
    instance = build_detector(registry, detector, params)
    if loaded is None:
        loaded = _load(path)
    scene = loaded.scene
    truth = loaded.truth
    if truth_path is not None:
        truth = _guard(load_truth, truth_path, scene.shape[:2])
    if out_dir is not None and out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"{out_dir}: --out must be a directory")

    started = time.perf_counter()
    try:
        instance.fit(scene)
        scores = np.asarray(instance.score(scene))
    except SceneError as exc:
        raise UserError(f"{path}: {exc}") from exc
    except ValueError as exc:  # scikit-learn's convention: parameters are validated in fit
        raise UserError(f"detector {detector!r} on {path}: {exc}") from exc
    seconds = time.perf_counter() - started
    if scores.shape != scene.shape[:2]:
        raise RuntimeError(
            f"detector {detector!r} returned shape {scores.shape}, expected {scene.shape[:2]}"
        )
    auc_roc = auc_pr = None
    if truth is not None:
        try:
            metrics = detection_metrics(scores, truth & scene.valid)
        except ValueError as exc:
            raise UserError(f"{truth_path or path}: {exc}") from exc
        auc_roc, auc_pr = metrics.auc_roc, metrics.auc_pr

    if out_dir is None:
        return DetectResult(
            detector, path, scene.shape, seconds, auc_roc, auc_pr, None, None, params
        )
    scores32 = scores.astype(np.float32, copy=False)
    stages: dict[str, Any] = dict(getattr(instance, "stages_", None) or {})
    image = colour_image(scene)  # computed once: a false-colour stand-in costs a pass over bands
    # The detector's own superpixels when it made them (kmeans-ae does), else SLIC on the
    # colour image, so a plugin detector gets the same targets as the built-ins.
    labels = stages.get("superpixels")
    if labels is None:
        labels = superpixels(image)
    priorities = prioritise(scores32, labels, scene.valid, k=targets)
    with staged_output(out_dir) as stage:
        np.save(stage / "scores.npy", scores32)
        title = f"{detector} on {scene.name}"
        if auc_roc is not None:
            title += f"  (AUC ROC {auc_roc:.4f}, PR {auc_pr:.4f})"
        save_heatmap(scores32, stage / "heatmap.png", title=title, truth=truth)
        figures = save_stage_figures(stages, image, stage)
        figures["priorities"] = save_priorities(priorities, image, stage)
        np.save(stage / "superpixels.npy", priorities.superpixels)
        result = DetectResult(
            detector, path, scene.shape, seconds, auc_roc, auc_pr,
            out_dir / "scores.npy", out_dir / "heatmap.png", params,
            targets=[t.to_dict() for t in priorities.targets],
            figures={name: out_dir / p.name for name, p in figures.items()},
        )  # fmt: skip
        (stage / "result.json").write_text(json.dumps(result.to_dict(), indent=2) + "\n")
    return result


def evaluate(
    registry: PluginRegistry,
    sources: Sequence[Path],
    *,
    detector: str = "rx",
    params: dict[str, Any] | None = None,
    on_progress: Callable[[Path, int, int], None] | None = None,
) -> EvaluateResult:
    """Run `detect` on every scene found in `sources` (folders are searched recursively).

    Scenes without ground truth are listed as skipped. Errors in the inputs stop the run with
    a `UserError` naming the file.
    """
    build_detector(registry, detector, dict(params or {}))  # fail fast on a bad name
    paths: list[Path] = []
    for source in sources:
        if source.is_dir():
            found = _guard(find_scenes, source)
            if not found:
                raise UserError(f"{source}: no scenes (.hdr, .mat, .npy, scene folders) found")
            paths.extend(found)
        elif source.exists():
            paths.append(source)
        else:
            raise UserError(f"{source}: no such file or directory")
    results: list[DetectResult] = []
    skipped: list[tuple[Path, str]] = []
    for index, path in enumerate(paths):
        if on_progress:
            on_progress(path, index, len(paths))
        loaded = _load(path)
        if loaded.truth is None:
            skipped.append((path, "no ground truth"))
            continue
        results.append(detect(registry, path, detector=detector, params=params, loaded=loaded))
    if on_progress:
        on_progress(paths[-1], len(paths), len(paths))
    return EvaluateResult(detector, results, skipped)


@contextmanager
def staged_output(out_dir: Path) -> Iterator[Path]:
    """Yield a staging folder; on success move its files into `out_dir`, else delete it.

    The staging folder sits beside `out_dir` (same file system, so the moves are renames).
    `out_dir` itself is created only when the staged work succeeded; entries already in it
    with the same names are replaced, others are left alone.
    """
    out_dir = out_dir.absolute()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        yield stage
        out_dir.mkdir(exist_ok=True)
        for item in stage.iterdir():
            target = out_dir / item.name
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)  # a rerun replaces a folder it wrote before, whole
            os.replace(item, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _load(path: Path) -> LoadedScene:
    return _guard(load_scene, path)


def _guard(action: Callable[..., _T], *args: Any) -> _T:
    try:
        return action(*args)
    except SceneError as exc:
        raise UserError(str(exc)) from exc


def _mean(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return float(np.mean(known)) if known else None
