"""The one geometric check of a registered pair: does frame b's depth, moved into frame a, agree with a's?

Every edge is judged by it, keyframe pairs and loop closures alike (``register.check``): frame b's valid depth
pixels (every ``stride``-th), moved into camera a by ``T_a_b``, must mostly land inside frame a's image on agreeing
depth, with a small median disagreement. Poses follow ``recon.types`` (``T_a_b`` maps points of camera b into a).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from recon.config import CheckConfig
from recon.geometry import backproject, nearest_pixels, transform_points
from recon.types import Frame


@dataclass
class OverlapResult:
    """Geometric agreement of two depth maps under a relative pose ``T_i_j``.

    overlap: fraction of frame j's sampled valid depth pixels that, moved into camera i, project inside
    frame i's image onto valid depth that agrees within the tolerance. area_overlap: the same share weighted by
    each pixel's footprint on the surface (depth squared: a pixel at depth z sees z^2 / (fx fy) square metres
    facing it), so a person near the camera counts by the little surface they hide, not by their pixels.
    residual: median |z_projected - depth_i| in metres over the pixels that land on valid depth in i (inf when
    none do). n_points: j's sampled valid pixels; n_in_view: those landing on valid depth in i; n_agree: those
    agreeing. points_i, points_j: (n_agree, 3) the agreeing pairs, metres, each in its own camera (points_i is frame
    i's depth back-projected at the landing pixel).
    """

    overlap: float
    residual: float
    n_points: int
    n_in_view: int
    n_agree: int
    points_i: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    points_j: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    area_overlap: float = 0.0


def depth_overlap(
    frame_i: Frame,
    frame_j: Frame,
    T_i_j: np.ndarray,
    tolerance: float = 0.04,
    tolerance_rel: float = 0.03,
    stride: int = 2,
) -> OverlapResult:
    """How well frame j's depth agrees with frame i's under ``T_i_j`` (points of camera j into camera i).

    Every ``stride``-th valid depth pixel of j is back-projected (frame j's intrinsics), moved by ``T_i_j``
    into camera i, projected with frame i's intrinsics and rounded to the nearest pixel. It agrees when it
    lands inside the image, in front of the camera, on valid depth d_i with
    ``|z - d_i| <= max(tolerance, tolerance_rel * d_i)`` (metres). Identical frames under the identity give 1.
    """
    points_j, _ = backproject(frame_j.depth, frame_j.intrinsics, stride=max(int(stride), 1))
    n_points = len(points_j)
    if n_points == 0:
        return OverlapResult(0.0, float("inf"), 0, 0, 0)
    q = transform_points(np.asarray(T_i_j, dtype=np.float64), points_j)
    z = q[:, 2]
    row, col, inside = nearest_pixels(q, frame_i.intrinsics, *frame_i.depth.shape)
    d_i = frame_i.depth[row, col].astype(np.float64)
    on_depth = (d_i > 0) & np.isfinite(d_i)
    if not np.any(on_depth):
        return OverlapResult(0.0, float("inf"), n_points, 0, 0)
    diff = np.abs(z[inside][on_depth] - d_i[on_depth])
    agree = diff <= np.maximum(tolerance, tolerance_rel * d_i[on_depth])
    K = frame_i.intrinsics
    col_a, row_a, z_a = col[on_depth][agree], row[on_depth][agree], d_i[on_depth][agree]
    points_i = np.stack([(col_a - K.cx) * z_a / K.fx, (row_a - K.cy) * z_a / K.fy, z_a], axis=1)
    agreeing_j = points_j[inside][on_depth][agree]
    return OverlapResult(
        overlap=float(agree.sum() / n_points),
        residual=float(np.median(diff)),
        n_points=n_points,
        n_in_view=int(on_depth.sum()),
        n_agree=int(agree.sum()),
        points_i=points_i,
        points_j=agreeing_j,
        area_overlap=float(np.square(agreeing_j[:, 2]).sum() / np.square(points_j[:, 2]).sum()),
    )


class GeometricCheck:
    """``register.check`` applied to pairs: the overlap of b in a under a pose, and why it fails ('' when it passes)."""

    def __init__(self, config: CheckConfig) -> None:
        self.config = config

    def __call__(self, frame_a: Frame, frame_b: Frame, T_a_b: np.ndarray) -> tuple[OverlapResult, str]:
        return self.judge(self.overlap(frame_a, frame_b, T_a_b))

    def overlap(self, frame_a: Frame, frame_b: Frame, T_a_b: np.ndarray) -> OverlapResult:
        """``depth_overlap`` of b in a under ``T_a_b`` with the check's tolerances and stride."""
        cfg = self.config
        return depth_overlap(frame_a, frame_b, T_a_b, cfg.depth_tolerance, cfg.depth_tolerance_rel, cfg.stride)

    def overlap_gain(
        self, frame_a: Frame, frame_b: Frame, T_a_b: np.ndarray, T_reference: np.ndarray, by_area: bool = False
    ) -> float:
        """How much more of b's sampled depth agrees under ``T_a_b`` than under ``T_reference`` (a share of the
        view, negative where less does; ``by_area``: of its surface, ``OverlapResult.area_overlap``): how two pose
        hypotheses of one pair compare by the depth."""
        ours, reference = self.overlap(frame_a, frame_b, T_a_b), self.overlap(frame_a, frame_b, T_reference)
        if by_area:
            return ours.area_overlap - reference.area_overlap
        return ours.overlap - reference.overlap

    def judge(self, ov: OverlapResult) -> tuple[OverlapResult, str]:
        """(``ov``, why it fails the check or '' when it passes)."""
        cfg = self.config
        problems = []
        if ov.overlap < cfg.min_overlap:
            problems.append(f"depth overlap {ov.overlap:.3f} < {cfg.min_overlap}")
        if not ov.residual <= cfg.max_residual:
            problems.append(f"depth residual {ov.residual:.4f} m > {cfg.max_residual}")
        return ov, ("geometric check: " + "; ".join(problems) if problems else "")


def positive_definite(M: np.ndarray, tol: float = 0.0) -> bool:
    """Whether M is a finite (6, 6) matrix whose symmetric part has all eigenvalues above ``tol``."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (6, 6) or not np.all(np.isfinite(M)):
        return False
    return bool(np.linalg.eigvalsh(0.5 * (M + M.T))[0] > tol)
