"""Trajectory and pairwise-registration metrics, numpy only (no file IO).

Trajectory metrics follow Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems" (IROS
2012): ATE (absolute trajectory error after aligning the estimate onto the ground truth with Umeyama)
and RPE (relative pose error over a fixed frame or time offset). Poses are (4, 4) ``T_world_cam``
(camera-to-world, metres); see ``recon.types``.

Pairwise metrics are those of UnsupervisedR&R (CVPR 2021, Sec. 5.1): rotation error in degrees,
translation error in centimetres and a chamfer error in centimetres, and accuracies at thresholds.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from recon.errors import ReconError
from recon.geometry import backproject, invert_pose, nearest_pixels, transform_points
from recon.types import Intrinsics, Sequence, Trajectory

__all__ = [
    "AteResult",
    "DepthScaleResult",
    "RpeResult",
    "associate",
    "ate",
    "chamfer_error_cm",
    "depth_consistent_scale",
    "trajectory_depth_scale",
    "format_table",
    "pairwise_summary",
    "rotation_error_deg",
    "rpe",
    "translation_error_cm",
    "umeyama_alignment",
]

# ------------------------------------------------------------------------------------------- trajectory


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one association of two lists of timestamps (seconds), like TUM's ``associate.py``.

    Every pair with ``|t_a[i] - t_b[j]| <= max_dt`` is a candidate; candidates are taken greedily by
    increasing ``|dt|`` (ties by index), skipping any whose ``i`` or ``j`` is already used.
    t_a: (N,), t_b: (M,), in any order. Returns (idx_a (K,), idx_b (K,)) int64, sorted by ``idx_a``.
    """
    t_a = np.asarray(t_a, dtype=np.float64).reshape(-1)
    t_b = np.asarray(t_b, dtype=np.float64).reshape(-1)
    order_b = np.argsort(t_b, kind="stable")
    sorted_b = t_b[order_b]
    lo = np.searchsorted(sorted_b, t_a - max_dt, side="left")
    hi = np.searchsorted(sorted_b, t_a + max_dt, side="right")
    counts = hi - lo
    cand_a = np.repeat(np.arange(len(t_a)), counts)
    offsets = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    cand_b = order_b[np.repeat(lo, counts) + offsets]
    dt = np.abs(t_a[cand_a] - t_b[cand_b])
    keep = dt <= max_dt
    cand_a, cand_b, dt = cand_a[keep], cand_b[keep], dt[keep]
    used_a = np.zeros(len(t_a), dtype=bool)
    used_b = np.zeros(len(t_b), dtype=bool)
    pairs = []
    for k in np.lexsort((cand_b, cand_a, dt)):
        i, j = cand_a[k], cand_b[k]
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            pairs.append((i, j))
    if not pairs:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    matched = np.array(sorted(pairs), dtype=np.int64)
    return matched[:, 0], matched[:, 1]


def umeyama_alignment(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = False
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (Umeyama 1991) minimising ``sum ||dst_k - (s R src_k + t)||^2``.

    src, dst: (N, 3) corresponding points. Returns R (3, 3) a proper rotation (det +1, never a
    reflection), t (3,), and s (1.0 unless ``with_scale``). Fewer than three non-collinear points leave
    R partly undetermined (any minimiser is returned).
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(src) != len(dst) or len(src) == 0:
        raise ValueError(f"need equally many (>= 1) points, got {len(src)} and {len(dst)}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    cov = b.T @ a / len(src)
    U, d, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = U @ np.diag(S) @ Vt
    s = 1.0
    if with_scale:
        var_src = float(np.mean(np.sum(a * a, axis=1)))
        if var_src <= 0.0:
            raise ValueError("cannot estimate a scale: all source points coincide")
        s = float(np.dot(d, S) / var_src)
    t = mu_dst - s * R @ mu_src
    return R, t, s


@dataclass
class AteResult:
    """Absolute trajectory error of an estimate against ground truth, metres.

    errors: (N,) distance between each matched ground-truth position and the aligned estimate.
    alignment: (4, 4) similarity ``[[s R, t], [0, 1]]`` mapping the estimate's world frame onto the
    ground truth's (identity when not aligned; rigid unless ``with_scale``). scale: its ``s``.
    gt_index, est_index: (N,) indices of the matched poses in each trajectory.
    """

    rmse: float
    mean: float
    median: float
    max: float
    std: float
    matched: int
    alignment: np.ndarray
    scale: float
    errors: np.ndarray
    gt_index: np.ndarray
    est_index: np.ndarray


def ate(
    gt: Trajectory, est: Trajectory, max_dt: float = 0.02, align: bool = True, with_scale: bool = False
) -> AteResult:
    """Absolute trajectory error (Sturm et al. 2012) of ``est`` against ``gt``, metres.

    Poses are associated by nearest timestamp (``associate``, ``max_dt`` seconds); with ``align`` the
    estimate is aligned onto the ground truth by Umeyama on the matched camera positions (SE(3), or
    Sim(3) with ``with_scale``). Errors are position differences; orientations do not enter ATE.
    Raises ValueError when no poses match.
    """
    gi, ei = associate(gt.timestamps, est.timestamps, max_dt)
    if len(gi) == 0:
        raise ValueError(f"no ground-truth and estimated timestamps within {max_dt} s of each other")
    p_gt, p_est = gt.positions[gi], est.positions[ei]
    S = np.eye(4)
    scale = 1.0
    if align:
        R, t, scale = umeyama_alignment(p_est, p_gt, with_scale=with_scale)
        S[:3, :3], S[:3, 3] = scale * R, t
    errors = np.linalg.norm(p_gt - transform_points(S, p_est), axis=1)
    return AteResult(
        rmse=float(np.sqrt(np.mean(errors**2))),
        mean=float(np.mean(errors)),
        median=float(np.median(errors)),
        max=float(np.max(errors)),
        std=float(np.std(errors)),
        matched=len(errors),
        alignment=S,
        scale=float(scale),
        errors=errors,
        gt_index=gi,
        est_index=ei,
    )


def view_alignment(gt: Trajectory, est: Trajectory, view_depth: float = 1.5, max_dt: float = 0.02) -> np.ndarray:
    """(4, 4) rigid alignment of ``est``'s world frame onto ``gt``'s that counts orientation, for comparing meshes.

    ``umeyama_alignment`` (no scale) on four points of every matched pose (``associate``): the camera centre and
    three points ``view_depth`` metres in front of it, mapped into each world. The ATE's alignment uses camera
    centres only, which leaves the rotation undetermined for a short, nearly straight trajectory
    (tum-fr1-desk-9: 30 degrees off): fine for the ATE, but a mesh 1-3 m away then lands far from its reference.
    Raises ValueError when no poses match.
    """
    gi, ei = associate(gt.timestamps, est.timestamps, max_dt)
    if len(gi) == 0:
        raise ValueError(f"no ground-truth and estimated timestamps within {max_dt} s of each other")
    view = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, view_depth], [0.5, 0.0, view_depth], [0.0, 0.5, view_depth]])

    def points(poses: np.ndarray) -> np.ndarray:
        return (np.einsum("nij,kj->nki", poses[:, :3, :3], view) + poses[:, None, :3, 3]).reshape(-1, 3)

    R, t, _ = umeyama_alignment(points(est.poses[ei]), points(gt.poses[gi]))
    align = np.eye(4)
    align[:3, :3], align[:3, 3] = R, t
    return align


@dataclass
class DepthScaleResult:
    """How well the depth images agree with a trajectory whose translations are scaled.

    scale: the scale of least disagreement (sub-grid, from a parabola through the best grid point and its
    neighbours); 1 means the trajectory's translations have the depth's metric scale, 0.85 that they are
    1 / 0.85 = 18% longer than the depth says. scales: (S,) the grid. disagreement: (S,) mean truncated depth
    disagreement at each scale, metres. pairs: frame pairs used.
    """

    scale: float
    scales: np.ndarray
    disagreement: np.ndarray
    pairs: int


def depth_consistent_scale(
    pairs: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]],
    intrinsics: Intrinsics,
    scales: np.ndarray | None = None,
    truncation: float = 0.03,
    depth_max: float = 3.0,
    stride: int = 4,
) -> DepthScaleResult:
    """The scale of relative poses' translations that makes the frames' depth agree best: a check of ground
    truth (or of an estimate) against the sensor's own metric, needing nothing else.

    pairs: (depth_i, depth_j, T_i_j): two (H, W) depth images in metres (0 invalid) and the (4, 4) pose of
    camera j in camera i (``inv(T_world_i) @ T_world_j``), metres; e.g. frames a fixed gap apart along a
    trajectory (scaling every pair's translation by s is scaling the whole trajectory). For each pair every
    ``stride``-th pixel of j's depth (below ``depth_max``) is moved into camera i with the translation multiplied
    by s, projected to the nearest pixel and compared with i's depth there; disagreements are truncated at
    ``truncation`` metres (occlusion, no overlap) and averaged. The disagreement at each scale is the mean over
    pairs. Raises ValueError for no pairs.
    """
    scales = np.round(np.arange(0.7, 1.3001, 0.01), 4) if scales is None else np.asarray(scales, dtype=np.float64)
    total, count = np.zeros(len(scales)), 0
    for depth_i, depth_j, T_i_j in pairs:
        points, _ = backproject(np.where(depth_j < depth_max, depth_j, 0.0), intrinsics, stride=stride)
        rotated = points @ np.asarray(T_i_j)[:3, :3].T
        t = np.asarray(T_i_j)[:3, 3]
        total += [_depth_disagreement(depth_i, rotated + s * t, intrinsics, truncation) for s in scales]
        count += 1
    if count == 0:
        raise ValueError("depth_consistent_scale: no frame pairs")
    mean = total / count
    return DepthScaleResult(_parabola_minimum(scales, mean), scales, mean, count)


def trajectory_depth_scale(
    sequence: Sequence,
    trajectory: Trajectory,
    gap: int = 5,
    max_pairs: int = 50,
    max_dt: float = 0.02,
    stride: int = 4,
) -> DepthScaleResult:
    """``depth_consistent_scale`` of ``trajectory`` (e.g. the ground truth, or an estimate) over ``sequence``'s
    depth: up to ``max_pairs`` evenly spread frame pairs ``gap`` frames apart whose timestamps both have a pose
    (nearest within ``max_dt`` seconds), every ``stride``-th pixel. Decodes two frames per pair; a pair with an
    unreadable frame is skipped. Raises ValueError when no pair is left."""
    frame_index, pose_index = associate(sequence.timestamps, trajectory.timestamps, max_dt)
    pose_at = dict(zip(frame_index.tolist(), trajectory.poses[pose_index], strict=True))
    starts = [i for i in sorted(pose_at) if i + gap in pose_at]
    if starts:
        starts = [starts[k] for k in np.unique(np.linspace(0, len(starts) - 1, max_pairs).round().astype(int))]
    return depth_consistent_scale(_readable_pairs(sequence, pose_at, starts, gap), sequence.intrinsics, stride=stride)


def _readable_pairs(
    sequence: Sequence, pose_at: dict[int, np.ndarray], starts: list[int], gap: int
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(depth_i, depth_j, T_i_j) for each start i and j = i + gap, skipping pairs with an unreadable frame."""
    for i in starts:
        try:
            depth_i, depth_j = sequence[i].depth, sequence[i + gap].depth
        except ReconError:
            continue
        yield depth_i, depth_j, invert_pose(pose_at[i]) @ pose_at[i + gap]


def _depth_disagreement(depth_i: np.ndarray, points_i: np.ndarray, intrinsics: Intrinsics, truncation: float) -> float:
    """Mean of min(|z - depth_i|, truncation) over the (M, 3) camera-i points that land on valid depth."""
    row, col, inside = nearest_pixels(points_i, intrinsics, *depth_i.shape)
    d = depth_i[row, col]
    on_depth = d > 0
    if not np.any(on_depth):
        return truncation
    return float(np.mean(np.minimum(np.abs(points_i[inside, 2][on_depth] - d[on_depth]), truncation)))


def _parabola_minimum(x: np.ndarray, y: np.ndarray) -> float:
    """The minimum of the parabola through the lowest sample of y(x) and its neighbours (the sample at an end)."""
    k = int(np.argmin(y))
    if k in (0, len(y) - 1):
        return float(x[k])
    (x0, x1, x2), (y0, y1, y2) = x[k - 1 : k + 2], y[k - 1 : k + 2]
    denom = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denom
    b = (x2**2 * (y0 - y1) + x1**2 * (y2 - y0) + x0**2 * (y1 - y2)) / denom
    return float(-b / (2 * a)) if a > 0 else float(x1)


@dataclass
class RpeResult:
    """Relative pose error: translation in metres, rotation in degrees, over ``count`` pose pairs.

    trans_errors, rot_errors: (count,) per pair. pairs: (count, 2) indices (i, j) into the matched
    poses (the order of ``associate``'s output).
    """

    trans_rmse: float
    trans_mean: float
    trans_median: float
    rot_rmse: float
    rot_mean: float
    rot_median: float
    count: int
    trans_errors: np.ndarray
    rot_errors: np.ndarray
    pairs: np.ndarray


def rpe(gt: Trajectory, est: Trajectory, delta: float = 1, unit: str = "frames", max_dt: float = 0.02) -> RpeResult:
    """Relative pose error (Sturm et al. 2012) of ``est`` against ``gt``.

    Poses are first associated by timestamp (``max_dt`` seconds). For each pair (i, j) of matched poses,
    ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q the ground truth and P the estimate; the translation
    error is ``||trans(E)||`` (metres), the rotation error the angle of ``rot(E)`` (degrees).
    unit="frames": j = i + delta (an integer >= 1) in the matched sequence. unit="seconds": j is the
    matched pose whose ground-truth time is nearest to ``t_i + delta``; pairs whose target time lies
    beyond the last pose (by more than ``max_dt``) or that find no later pose are skipped.
    No alignment is needed (RPE is invariant to the choice of world frame). Raises ValueError when no
    pair exists.
    """
    gi, ei = associate(gt.timestamps, est.timestamps, max_dt)
    times = gt.timestamps[gi]
    order = np.argsort(times, kind="stable")
    gi, ei, times = gi[order], ei[order], times[order]
    i, j = _rpe_pairs(times, delta, unit, max_dt)
    if len(i) == 0:
        raise ValueError(f"no pose pairs {delta} {unit} apart among {len(gi)} matched poses")
    Q, P = gt.poses[gi], est.poses[ei]
    rel_gt = invert_pose(Q[i]) @ Q[j]
    rel_est = invert_pose(P[i]) @ P[j]
    E = invert_pose(rel_gt) @ rel_est
    trans = np.linalg.norm(E[:, :3, 3], axis=1)
    rot = np.asarray(_angle_deg(E[:, :3, :3]), dtype=np.float64)
    return RpeResult(
        trans_rmse=float(np.sqrt(np.mean(trans**2))),
        trans_mean=float(np.mean(trans)),
        trans_median=float(np.median(trans)),
        rot_rmse=float(np.sqrt(np.mean(rot**2))),
        rot_mean=float(np.mean(rot)),
        rot_median=float(np.median(rot)),
        count=len(trans),
        trans_errors=trans,
        rot_errors=rot,
        pairs=np.stack([i, j], axis=1),
    )


def _rpe_pairs(times: np.ndarray, delta: float, unit: str, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i (K,), j (K,)) into the time-sorted matched poses."""
    n = len(times)
    if unit == "frames":
        step = int(delta)
        if step != delta or step < 1:
            raise ValueError(f"delta={delta!r} frames: must be an integer >= 1")
        i = np.arange(max(n - step, 0))
        return i, i + step
    if unit == "seconds":
        if not delta > 0:
            raise ValueError(f"delta={delta!r} seconds: must be positive")
        if n == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        target = times + delta
        j = _nearest_index(times, target)
        i = np.arange(n)
        keep = (j > i) & (target <= times[-1] + max_dt)
        return i[keep], j[keep]
    raise ValueError(f"unit={unit!r}: expected 'frames' or 'seconds'")


def _nearest_index(sorted_times: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the nearest entry of increasing ``sorted_times`` to each query (ties to the earlier)."""
    if len(sorted_times) == 1:
        return np.zeros(len(query), dtype=np.int64)
    hi = np.clip(np.searchsorted(sorted_times, query), 1, len(sorted_times) - 1)
    lo = hi - 1
    return np.where(np.abs(query - sorted_times[lo]) <= np.abs(sorted_times[hi] - query), lo, hi)


# --------------------------------------------------------------------------------------------- pairwise


def rotation_error_deg(R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray | float:
    """``arccos((tr(R_pred R_gt^T) - 1) / 2)`` in degrees, in [0, 180] (see ``_angle_deg`` for precision).

    R_pred, R_gt: (3, 3) or stacks (..., 3, 3); (4, 4) poses are accepted (their rotation is used).
    """
    Rp, Rg = _rotation_part(R_pred), _rotation_part(R_gt)
    error = _angle_deg(Rp @ np.swapaxes(Rg, -1, -2))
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


def _angle_deg(R: np.ndarray) -> np.ndarray:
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
