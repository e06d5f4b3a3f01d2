"""Reconstruction quality of a mesh against a reference surface, from point samples (numpy + scipy).

The usual definitions (e.g. Knapitsch et al., "Tanks and Temples", 2017): accuracy is the mean distance
from predicted points to the reference, completeness the mean distance from reference points to the
prediction, precision / recall the fractions of those distances below a threshold, and the F-score their
harmonic mean. Both point sets must be in the same frame and unit (recon: world frame, metres).
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["mesh_accuracy_completeness", "nearest_distances"]

logger = logging.getLogger(__name__)


def nearest_distances(query: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) distance from each of the (N, 3) query points to its nearest neighbour among (M, 3) points."""
    if len(points) == 0:
        return np.full(len(query), np.inf)
    distances, _ = cKDTree(np.asarray(points, dtype=np.float64)).query(np.asarray(query, dtype=np.float64), k=1)
    return np.asarray(distances, dtype=np.float64)


def mesh_accuracy_completeness(
    pred_points: np.ndarray, ref_points: np.ndarray, threshold: float = 0.05
) -> dict[str, float]:
    """Accuracy, completeness, precision, recall and F-score of predicted against reference points.

    pred_points: (N, 3), e.g. the fused mesh's vertices or samples of its surface. ref_points: (M, 3),
    samples of the reference surface (only its observed part, for a meaningful completeness). threshold:
    distance, in the points' unit, under which a point counts as matched (strictly less).

    Returns ``accuracy`` (mean pred -> ref distance), ``completeness`` (mean ref -> pred distance),
    ``precision`` (fraction of pred within threshold of ref), ``recall`` (fraction of ref within threshold
    of pred) and ``fscore`` (2 P R / (P + R), 0 when both are 0). An empty prediction gives infinite
    distances and zero scores; an empty reference raises ValueError.
    """
    pred = _points(pred_points, "pred_points")
    ref = _points(ref_points, "ref_points")
    if len(ref) == 0:
        raise ValueError("ref_points is empty: nothing to compare against")
    if threshold <= 0:
        raise ValueError(f"threshold must be > 0, got {threshold}")
    if len(pred) == 0:
        logger.warning("mesh metrics of an empty prediction")
        return {"accuracy": np.inf, "completeness": np.inf, "precision": 0.0, "recall": 0.0, "fscore": 0.0}
    d_pred = nearest_distances(pred, ref)
    d_ref = nearest_distances(ref, pred)
    precision = float(np.mean(d_pred < threshold))
    recall = float(np.mean(d_ref < threshold))
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        "accuracy": float(np.mean(d_pred)),
        "completeness": float(np.mean(d_ref)),
        "precision": precision,
        "recall": recall,
        "fscore": float(fscore),
    }


def _points(points: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got shape {array.shape}")
    return array
