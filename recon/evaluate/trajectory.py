"""Trajectory metrics, numpy only (no file IO): association, Umeyama alignment, ATE, RPE, view alignment.

The metrics follow Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems" (IROS 2012): ATE
(absolute trajectory error after aligning the estimate onto the ground truth with Umeyama) and RPE (relative
pose error over a fixed frame or time offset). Poses are (4, 4) ``T_world_cam`` (camera-to-world, metres);
see ``recon.types``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.evaluate.pairs import angle_deg
from recon.geometry import invert_pose, transform_points
from recon.types import Trajectory

__all__ = ["AteResult", "RpeResult", "associate", "ate", "rpe", "umeyama_alignment", "view_alignment"]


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
    rot = np.asarray(angle_deg(E[:, :3, :3]), dtype=np.float64)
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
