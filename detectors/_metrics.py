"""Detection metrics against pixel ground truth: AUC of ROC and of precision-recall."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["DetectionMetrics", "detection_metrics"]


@dataclass(frozen=True)
class DetectionMetrics:
    """Areas under the ROC and precision-recall curves over the scored pixels.

    Attributes:
        auc_roc: Area under the ROC curve.
        auc_pr: Average precision (the step-wise area under the precision-recall curve).
        n_pixels: Pixels scored (valid and finite).
        n_anomalous: Of those, the anomalous ones.
    """

    auc_roc: float
    auc_pr: float
    n_pixels: int
    n_anomalous: int


def detection_metrics(
    scores: npt.NDArray[np.floating], truth: npt.NDArray[np.bool_]
) -> DetectionMetrics:
    """AUC of ROC and average precision of `scores` against `truth`, over finite scores.

    Raises:
        ValueError: If the shapes differ, or the scored pixels hold only one class.
    """
    from sklearn.metrics import average_precision_score, roc_auc_score

    if scores.shape != truth.shape:
        raise ValueError(f"scores have shape {scores.shape}, truth has {truth.shape}")
    scored = np.isfinite(scores)
    y_true = truth[scored]
    y_score = scores[scored]
    positives = int(y_true.sum())
    if positives == 0 or positives == y_true.size:
        raise ValueError(
            f"ground truth has {positives} anomalous of {y_true.size} scored pixels: AUC needs both"
        )
    return DetectionMetrics(
        auc_roc=float(roc_auc_score(y_true, y_score)),
        auc_pr=float(average_precision_score(y_true, y_score)),
        n_pixels=int(y_true.size),
        n_anomalous=positives,
    )
