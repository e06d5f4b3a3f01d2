"""The pairwise-registration metrics of UnsupervisedR&R (CVPR 2021, Sec. 5.1), numpy + scipy, no file IO.

Rotation error in degrees, translation error in centimetres and a chamfer error in centimetres, their
accuracies at the paper's thresholds (``pairwise_summary``) and a markdown table of such summaries.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.spatial import cKDTree

from recon.geometry import transform_points

__all__ = [
    "angle_deg",
    "chamfer_error_cm",
    "format_table",
    "pairwise_summary",
    "rotation_error_deg",
    "translation_error_cm",
]


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray | float:
    """``arccos((tr(R_pred R_gt^T) - 1) / 2)`` in degrees, in [0, 180] (see ``angle_deg`` for precision).

    R_pred, R_gt: (3, 3) or stacks (..., 3, 3); (4, 4) poses are accepted (their rotation is used).
    """
    Rp, Rg = _rotation_part(R_pred), _rotation_part(R_gt)
    error = angle_deg(Rp @ np.swapaxes(Rg, -1, -2))
    return float(error) if np.ndim(error) == 0 else error


def translation_error_cm(t_pred: np.ndarray, t_gt: np.ndarray) -> np.ndarray | float:
    """``||t_pred - t_gt|| * 100``: translation error in centimetres of translations given in metres.

    t_pred, t_gt: (3,) or stacks (..., 3); (4, 4) poses are accepted (their translation is used).
    """
    diff = _translation_part(t_pred) - _translation_part(t_gt)
    error = np.linalg.norm(diff, axis=-1) * 100.0
    return float(error) if np.ndim(error) == 0 else error


def chamfer_error_cm(
    points: np.ndarray, T_pred: np.ndarray, T_gt: np.ndarray, max_points: int = 4096, seed: int = 0
) -> float:
    """Chamfer error (cm) between one view's points moved by the predicted and the true relative pose.

    points: (N, 3) the source view b's points in camera b's frame, metres. T_pred, T_gt: (4, 4)
    ``T_a_b`` (b into a), predicted and ground truth. With ``X_gt = T_gt(P)`` and ``X_pr = T_pred(P)``:
    ``mean_p min_q ||X_gt_p - X_pr_q|| + mean_q min_p ||X_pr_q - X_gt_p||`` (a sum of two means of
    Euclidean, not squared, distances), times 100. For speed, at most ``max_points`` points are used: a
    random subset without replacement drawn with ``seed`` (the same subset for both clouds), so the
    value is deterministic. Zero when the poses agree; ValueError for an empty cloud.
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        raise ValueError("chamfer error of an empty point cloud")
    if len(P) > max_points:
        P = P[np.random.default_rng(seed).choice(len(P), size=max_points, replace=False)]
    X_gt = transform_points(np.asarray(T_gt, dtype=np.float64), P)
    X_pr = transform_points(np.asarray(T_pred, dtype=np.float64), P)
    gt_to_pr = cKDTree(X_pr).query(X_gt)[0]
    pr_to_gt = cKDTree(X_gt).query(X_pr)[0]
    return float((np.mean(gt_to_pr) + np.mean(pr_to_gt)) * 100.0)


ROTATION_THRESHOLDS_DEG = (5, 10, 45)
TRANSLATION_THRESHOLDS_CM = (5, 10, 25)
CHAMFER_THRESHOLDS_CM = (1, 5, 10)
"""The paper's accuracy thresholds (Table 1)."""


def pairwise_summary(
    rot_deg: np.ndarray, trans_cm: np.ndarray, chamfer_cm: np.ndarray, failed: np.ndarray | None = None
) -> dict[str, float]:
    """Accuracies and error statistics of pairwise registrations, as in the paper's Table 1.

    rot_deg, trans_cm, chamfer_cm: (N,) per-pair errors in degrees / cm. failed: (N,) bool, pairs
    whose registration failed. A failed pair counts as wrong in every accuracy whatever its errors; in
    the means and medians its errors are used as given, so the caller passes, for failed pairs, the
    errors of the pose it falls back to (the identity, as ``PairResult.failed`` returns).
    An accuracy is the percentage of all N pairs with error <= threshold (``rot_acc_5``: within 5 deg).

    Returns flat keys: ``pairs``, ``failed`` (counts), ``rot_acc_{5,10,45}``, ``trans_acc_{5,10,25}``,
    ``chamfer_acc_{1,5,10}`` (percent), ``rot_mean``, ``rot_median`` (deg), ``trans_mean``,
    ``trans_median``, ``chamfer_mean``, ``chamfer_median`` (cm). With N = 0 the statistics are nan.
    """
    errors = {
        "rot": (np.asarray(rot_deg, dtype=np.float64).reshape(-1), ROTATION_THRESHOLDS_DEG),
        "trans": (np.asarray(trans_cm, dtype=np.float64).reshape(-1), TRANSLATION_THRESHOLDS_CM),
        "chamfer": (np.asarray(chamfer_cm, dtype=np.float64).reshape(-1), CHAMFER_THRESHOLDS_CM),
    }
    n = len(errors["rot"][0])
    if any(len(e) != n for e, _ in errors.values()):
        raise ValueError("rot_deg, trans_cm and chamfer_cm must have the same length")
    bad = np.zeros(n, dtype=bool) if failed is None else np.asarray(failed, dtype=bool).reshape(-1)
    if len(bad) != n:
        raise ValueError(f"failed has {len(bad)} entries for {n} pairs")
    summary: dict[str, float] = {"pairs": n, "failed": int(bad.sum())}
    for name, (values, thresholds) in errors.items():
        for threshold in thresholds:
            good = (values <= threshold) & ~bad
            summary[f"{name}_acc_{threshold}"] = float(100.0 * good.mean()) if n else float("nan")
        summary[f"{name}_mean"] = float(np.mean(values)) if n else float("nan")
        summary[f"{name}_median"] = float(np.median(values)) if n else float("nan")
    return summary


def format_table(rows: Mapping[str, Mapping[str, object]], label: str = "", digits: int = 1) -> str:
    """A markdown table: one row per key of ``rows``, one column per key of the inner dicts.

    Columns appear in first-seen order; missing cells are empty; floats get ``digits`` decimals, other
    values ``str``. label: the header of the first (row name) column.
    """
    columns: list[str] = []
    for row in rows.values():
        columns.extend(k for k in row if k not in columns)

    def cell(value: object) -> str:
        if isinstance(value, (float, np.floating)):
            return f"{float(value):.{digits}f}"
        return str(value)

    lines = [
        "| " + " | ".join([label, *columns]) + " |",
        "|" + "|".join(["---"] * (len(columns) + 1)) + "|",
    ]
    for name, row in rows.items():
        lines.append("| " + " | ".join([str(name), *(cell(row[c]) if c in row else "" for c in columns)]) + " |")
    return "\n".join(lines) + "\n"


def angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle in degrees of (..., 3, 3) rotations: ``arccos((tr R - 1) / 2)``, evaluated as
    ``atan2(sin, cos)`` with the sine from the antisymmetric part, so that angles near 0 keep full precision
    (arccos alone resolves nothing below about 1e-6 degrees)."""
    R = np.asarray(R, dtype=np.float64)
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = 0.5 * np.linalg.norm(axis, axis=-1)
    cos = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def _rotation_part(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    return R[..., :3, :3] if R.shape[-2:] == (4, 4) else R


def _translation_part(t: np.ndarray) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    return t[..., :3, 3] if t.shape[-2:] == (4, 4) else t
