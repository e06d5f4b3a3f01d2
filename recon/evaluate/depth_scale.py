"""The depth-consistent scale: how well a trajectory's translations agree with the frames' own metric depth.

A check of ground truth (or of an estimate) against the sensor, needing nothing else: numpy only, no file IO
beyond decoding the sequence's frames. Poses are (4, 4) ``T_world_cam`` (camera-to-world, metres).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from recon.errors import ReconError
from recon.evaluate.trajectory import associate
from recon.geometry import backproject, invert_pose, nearest_pixels
from recon.types import Intrinsics, Sequence, Trajectory

__all__ = ["DepthScaleResult", "depth_consistent_scale", "trajectory_depth_scale"]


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
