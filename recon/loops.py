"""The loops stage: loop-closure candidates between keyframes, and their verification by registration.

Candidates come from two sources (``find_candidates``):

- appearance: cosine similarity of one global descriptor per keyframe, its top-k beyond a minimum frame
  gap. Any (N, D) descriptor array works (e.g. pooled learned features); ``appearance_descriptor`` is a
  cheap default that needs no model (a normalised colour thumbnail, a grid of gradient-orientation
  histograms and a hue-saturation histogram).
- proximity in the current pose estimate: camera centres within a radius and optical axes within an
  angle, beyond the same gap.

Each candidate (i, j) is then registered (``method.register(frame_i, frame_j)``) and accepted only if
the registration is confident and its pose is geometrically consistent with both depth maps
(``depth_overlap``): frame j's valid depth pixels, moved into frame i by ``T_i_j``, must mostly land
inside frame i's image on agreeing depth. Every candidate comes back as a ``LoopEdge``, kept or not,
with the reason, for the report.

Poses follow ``recon.types``: ``T_world_cam`` camera-to-world, ``T_i_j`` maps points of camera j into
camera i, information (6, 6) ordered (rotation, translation) for a left perturbation.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from recon.config import LoopConfig
from recon.errors import ConfigError
from recon.geometry import (
    backproject,
    invert_pose,
    nearest_pixels,
    relative_pose,
    rotation_angle_deg,
    transform_points,
)
from recon.pairwise.base import PairwiseMethod, correspondence_information, register_many
from recon.types import Frame, PairResult, Sequence

__all__ = [
    "LoopCandidate",
    "LoopEdge",
    "OverlapResult",
    "appearance_descriptor",
    "appearance_descriptors",
    "depth_overlap",
    "find_candidates",
    "normalize_descriptors",
    "score_candidates",
    "verify_candidates",
]

logger = logging.getLogger(__name__)

FrameSource = Sequence | Callable[[int], Frame]
"""Where verification gets frames: a ``Sequence`` (indexed by frame index) or a function of the frame index."""

# ------------------------------------------------------------------------------------------ descriptors

_THUMB_SIZE = (16, 12)  # (width, height) of the colour thumbnail
_GRAD_SIZE = (64, 48)  # (width, height) of the image the gradient histograms are computed on
_GRAD_CELLS = (4, 4)  # (columns, rows) of the gradient-histogram grid
_GRAD_BINS = 8  # unsigned orientation bins over [0, pi)
_HS_BINS = (8, 4)  # hue x saturation bins
_BLOCK_WEIGHTS = (1.0, 1.0, 0.5)  # thumbnail, gradients, colour histogram


def appearance_descriptor(frame: Frame | np.ndarray) -> np.ndarray:
    """A cheap global appearance descriptor of one frame, (D,) float32, L2-normalised (D = 736).

    frame: a ``Frame`` or its colour image (H, W, 3) uint8 RGB; depth is not used. Three blocks, each
    L2-normalised, weighted and concatenated: a 16 x 12 colour thumbnail with each channel standardised
    (insensitive to exposure), 8-bin unsigned gradient-orientation histograms on a 4 x 4 grid of a
    64 x 48 grey image, and a square-rooted 8 x 4 hue-saturation histogram (viewpoint-tolerant). Any
    image size works; descriptors of the same camera are comparable by their dot product (cosine).
    """
    color = frame.color if isinstance(frame, Frame) else np.asarray(frame)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {color.shape} {color.dtype}")
    blocks = (_thumbnail_block(color), _gradient_block(color), _hue_saturation_block(color))
    parts = [w * _unit(b) for w, b in zip(_BLOCK_WEIGHTS, blocks, strict=True)]
    return _unit(np.concatenate(parts)).astype(np.float32)


def appearance_descriptors(frames: Iterable[Frame | np.ndarray]) -> np.ndarray:
    """(N, D) float32 ``appearance_descriptor`` of each frame (or RGB image), in order."""
    rows = [appearance_descriptor(f) for f in frames]
    if not rows:
        return np.zeros((0, 0), dtype=np.float32)
    return np.stack(rows)


def normalize_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """(N, D) float32 rows scaled to unit L2 norm (all-zero rows stay zero); accepts any (N, D) array."""
    d = np.asarray(descriptors, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"descriptors must be (N, D), got shape {d.shape}")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(norm > 0, norm, 1.0)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _thumbnail_block(color: np.ndarray) -> np.ndarray:
    """(16 * 12 * 3,) thumbnail, blurred before the area resize, each channel zero-mean and unit-std."""
    small = cv2.resize(color, _THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float64)
    small = cv2.GaussianBlur(small, (3, 3), 0.8)
    small -= small.mean(axis=(0, 1))
    small /= small.std(axis=(0, 1)) + 1e-6
    return small.reshape(-1)


def _gradient_block(color: np.ndarray) -> np.ndarray:
    """(4 * 4 * 8,) HOG-like block: magnitude-weighted orientation histograms per cell, each cell normalised."""
    grey = cv2.cvtColor(cv2.resize(color, _GRAD_SIZE, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    grey = grey.astype(np.float32) / 255.0
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    magnitude = np.hypot(gx, gy)
    angle = np.mod(np.arctan2(gy, gx), np.pi)
    bins = np.minimum((angle / np.pi * _GRAD_BINS).astype(np.int64), _GRAD_BINS - 1)
    h, w = grey.shape
    cols, rows = _GRAD_CELLS
    cell = (np.arange(h)[:, None] * rows // h) * cols + (np.arange(w)[None, :] * cols // w)
    index = cell * _GRAD_BINS + bins
    hist = np.bincount(index.reshape(-1), weights=magnitude.reshape(-1), minlength=cols * rows * _GRAD_BINS)
    hist = hist.reshape(cols * rows, _GRAD_BINS)
    hist /= np.linalg.norm(hist, axis=1, keepdims=True) + 1e-6
    hist = np.sqrt(hist)  # soften dominant orientations
    return (hist - hist.mean()).reshape(-1)


def _hue_saturation_block(color: np.ndarray) -> np.ndarray:
    """(8 * 4,) square-rooted, L1-normalised hue-saturation histogram (Hellinger kernel under the dot product)."""
    small = cv2.resize(color, _GRAD_SIZE, interpolation=cv2.INTER_AREA)
    hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV)  # H in [0, 180), S in [0, 256)
    hue = np.minimum(hsv[..., 0].astype(np.int64) * _HS_BINS[0] // 180, _HS_BINS[0] - 1)
    sat = np.minimum(hsv[..., 1].astype(np.int64) * _HS_BINS[1] // 256, _HS_BINS[1] - 1)
    hist = np.bincount((hue * _HS_BINS[1] + sat).reshape(-1), minlength=_HS_BINS[0] * _HS_BINS[1]).astype(np.float64)
    return np.sqrt(hist / max(hist.sum(), 1.0))


# ------------------------------------------------------------------------------------------- candidates


@dataclass(frozen=True)
class LoopCandidate:
    """A candidate loop between keyframes with frame indices i < j, and why it was proposed.

    source: ``"appearance"``, ``"proximity"`` or ``"both"``. similarity: cosine similarity of the two
    descriptors (NaN without descriptors). distance: metres between the camera centres and angle: degrees
    between the optical axes, in the current estimate (NaN without poses).
    """

    i: int
    j: int
    source: str
    similarity: float = float("nan")
    distance: float = float("nan")
    angle: float = float("nan")


def find_candidates(
    descriptors: np.ndarray | None,
    poses: np.ndarray | None,
    keyframe_ids: np.ndarray | list[int] | None,
    config: LoopConfig,
) -> list[tuple[int, int]]:
    """Loop-closure candidate pairs (i, j), i < j, as frame indices from ``keyframe_ids``.

    descriptors: (N, D) one global descriptor per keyframe (any kind; rows are L2-normalised here) or
    None to skip appearance. poses: (N, 4, 4) current ``T_world_cam`` estimate per keyframe
    (camera-to-world, metres) or None to skip proximity. keyframe_ids: (N,) frame index of each keyframe
    (None: 0 .. N-1). Pairs closer than ``config.min_frame_gap`` in frame index are never proposed.
    Deduplicated and capped at ``config.max_candidates``; see ``score_candidates`` for the details.
    """
    return [(c.i, c.j) for c in score_candidates(descriptors, poses, keyframe_ids, config)]


def score_candidates(
    descriptors: np.ndarray | None,
    poses: np.ndarray | None,
    keyframe_ids: np.ndarray | list[int] | None,
    config: LoopConfig,
) -> list[LoopCandidate]:
    """``find_candidates`` with each pair's source and scores (``LoopCandidate``), in order of rank.

    Appearance: for each keyframe, its ``appearance_top_k`` most similar keyframes beyond the gap with a
    cosine similarity of at least ``appearance_min_similarity``, ranked by similarity. Proximity: camera
    centres within ``proximity_radius`` metres and optical axes within ``proximity_max_angle_deg``,
    ranked by ``proximity_rank``. The cap takes the two ranked lists alternately, so neither source starves the other.
    """
    n = _count(descriptors, poses, keyframe_ids)
    ids = np.arange(n, dtype=np.int64) if keyframe_ids is None else np.asarray(keyframe_ids, dtype=np.int64)
    desc = normalize_descriptors(descriptors) if descriptors is not None else None
    appearance = _appearance_pairs(desc, ids, config) if desc is not None else []
    proximity = _proximity_pairs(np.asarray(poses, dtype=np.float64), ids, config) if poses is not None else []
    ranked = _merge_alternately(appearance, proximity, config.max_candidates)
    out = [_describe(a, b, source, desc, poses, ids) for a, b, source in ranked]
    logger.info(
        "loop candidates: %d (%d by appearance, %d by proximity before merging) among %d keyframes",
        len(out),
        len(appearance),
        len(proximity),
        n,
    )
    return out


def _count(descriptors: np.ndarray | None, poses: np.ndarray | None, keyframe_ids: Any) -> int:
    """The number of keyframes N, checking that the inputs given agree on it."""
    given = {"descriptors": descriptors, "poses": poses, "keyframe_ids": keyframe_ids}
    sizes = {name: len(value) for name, value in given.items() if value is not None}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"inputs disagree on the number of keyframes: {sizes}")
    return next(iter(sizes.values()), 0)


def _appearance_pairs(desc: np.ndarray, ids: np.ndarray, config: LoopConfig) -> list[tuple[int, int, float]]:
    """(a, b, similarity) with a < b positions into the keyframe arrays, best first.

    desc: (N, D) L2-normalised rows. Each row's top ``appearance_top_k`` similarities beyond the gap
    and above the threshold; similarity rows are computed in chunks so that memory stays O(chunk * N).
    """
    n, k = len(desc), config.appearance_top_k
    if n < 2 or k <= 0:
        return []
    best: dict[tuple[int, int], float] = {}
    chunk = max(1, 2**22 // max(n, 1))
    for start in range(0, n, chunk):
        rows = np.arange(start, min(start + chunk, n))
        sim = desc[rows] @ desc.T  # (R, N)
        sim[np.abs(ids[rows, None] - ids[None, :]) < max(config.min_frame_gap, 1)] = -np.inf
        top = np.argpartition(-sim, k - 1, axis=1)[:, :k] if k < n else np.argsort(-sim, axis=1)
        for r, cols in zip(rows, top, strict=True):
            for c in cols:
                s = float(sim[r - start, c])
                if s >= config.appearance_min_similarity:
                    key = (min(r, c), max(r, c))
                    best[key] = max(best.get(key, -np.inf), s)
    return sorted(((a, b, s) for (a, b), s in best.items()), key=lambda t: (-t[2], t[0], t[1]))


def _proximity_pairs(poses: np.ndarray, ids: np.ndarray, config: LoopConfig) -> list[tuple[int, int, float]]:
    """(a, b, distance) with a < b positions, centres within the radius and axes within the angle, best first
    by ``config.proximity_rank`` (distance, or distance / sqrt(frame gap)).

    poses: (N, 4, 4) ``T_world_cam``; the optical axis of a camera is its rotation's third column.
    """
    if len(poses) < 2 or config.proximity_radius <= 0:
        return []
    centres, axes = poses[:, :3, 3], poses[:, :3, 2]
    pairs = cKDTree(centres).query_pairs(config.proximity_radius, output_type="ndarray")
    if len(pairs) == 0:
        return []
    a, b = pairs[:, 0], pairs[:, 1]
    cos = np.einsum("ij,ij->i", axes[a], axes[b])
    keep = (np.abs(ids[a] - ids[b]) >= config.min_frame_gap) & (
        cos >= np.cos(np.radians(config.proximity_max_angle_deg))
    )
    a, b = a[keep], b[keep]
    dist = np.linalg.norm(centres[a] - centres[b], axis=1)
    if config.proximity_rank not in ("distance", "drift"):
        raise ConfigError(f"loops.proximity_rank: {config.proximity_rank!r} is not 'distance' or 'drift'")
    rank = dist if config.proximity_rank == "distance" else dist / np.sqrt(np.abs(ids[a] - ids[b]).astype(float))
    order = np.lexsort((b, a, rank))
    return [(int(a[o]), int(b[o]), float(dist[o])) for o in order]


def _merge_alternately(
    appearance: list[tuple[int, int, float]], proximity: list[tuple[int, int, float]], cap: int
) -> list[tuple[int, int, str]]:
    """Interleave two ranked pair lists without duplicates, up to ``cap`` pairs (cap <= 0: no cap)."""
    in_app = {(a, b) for a, b, _ in appearance}
    in_prox = {(a, b) for a, b, _ in proximity}
    limit = cap if cap > 0 else len(in_app | in_prox)
    out: list[tuple[int, int, str]] = []
    seen: set[tuple[int, int]] = set()
    for k in range(max(len(appearance), len(proximity))):
        for ranked in (appearance, proximity):
            if k < len(ranked) and len(out) < limit:
                key = ranked[k][:2]
                if key not in seen:
                    seen.add(key)
                    both = key in in_app and key in in_prox
                    out.append((*key, "both" if both else ("appearance" if key in in_app else "proximity")))
    return out


def _describe(
    a: int, b: int, source: str, desc: np.ndarray | None, poses: np.ndarray | None, ids: np.ndarray
) -> LoopCandidate:
    """A ``LoopCandidate`` for positions a, b: frame indices ordered i < j, with its scores."""
    if ids[a] > ids[b]:
        a, b = b, a
    similarity = float(desc[a] @ desc[b]) if desc is not None else float("nan")
    distance = angle = float("nan")
    if poses is not None:
        pa, pb = np.asarray(poses[a], dtype=np.float64), np.asarray(poses[b], dtype=np.float64)
        distance = float(np.linalg.norm(pa[:3, 3] - pb[:3, 3]))
        angle = float(np.degrees(np.arccos(np.clip(pa[:3, 2] @ pb[:3, 2], -1.0, 1.0))))
    return LoopCandidate(int(ids[a]), int(ids[b]), source, similarity, distance, angle)


# ------------------------------------------------------------------------------------------ verification


@dataclass
class OverlapResult:
    """Geometric agreement of two depth maps under a relative pose ``T_i_j``.

    overlap: fraction of frame j's sampled valid depth pixels that, moved into camera i, project inside
    frame i's image onto valid depth that agrees within the tolerance. residual: median |z_projected -
    depth_i| in metres over the pixels that land on valid depth in i (inf when none do). n_points: j's
    sampled valid pixels; n_in_view: those landing on valid depth in i; n_agree: those agreeing.
    points_i, points_j: (n_agree, 3) the agreeing pairs, metres, each in its own camera (points_i is frame
    i's depth back-projected at the landing pixel).
    """

    overlap: float
    residual: float
    n_points: int
    n_in_view: int
    n_agree: int
    points_i: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    points_j: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)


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
    return OverlapResult(
        overlap=float(agree.sum() / n_points),
        residual=float(np.median(diff)),
        n_points=n_points,
        n_in_view=int(on_depth.sum()),
        n_agree=int(agree.sum()),
        points_i=points_i,
        points_j=points_j[inside][on_depth][agree],
    )


@dataclass
class LoopEdge:
    """A verified loop-closure candidate between frames i < j, kept (``accepted``) or not.

    T_i_j: (4, 4) float64, maps points of camera j into camera i (the identity when registration failed).
    information: (6, 6) float64, ordered (rotation, translation), left perturbation of ``T_i_j``; the
    method's own when positive definite, else from the depth-overlap correspondences (zeros when neither is).
    confidence: the registration's, in [0, 1]. overlap, residual: ``depth_overlap`` (NaN when registration
    failed); residual in metres. reason: why it was rejected ('' when accepted). source: the candidate's
    (``LoopCandidate.source``, '' when given as a bare pair). seconds: registration plus checks.
    estimate_translation (metres), estimate_rotation (degrees): how far ``T_i_j`` is from the relative pose
    of the current estimate (NaN without poses).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    accepted: bool
    reason: str
    confidence: float = 0.0
    overlap: float = float("nan")
    residual: float = float("nan")
    source: str = ""
    seconds: float = 0.0
    estimate_translation: float = float("nan")
    estimate_rotation: float = float("nan")

    def summary(self) -> dict[str, Any]:
        """A flat, JSON-friendly dict of the scalars (no matrices), for the report's loop table."""
        return {
            "i": self.i,
            "j": self.j,
            "accepted": self.accepted,
            "reason": self.reason,
            "source": self.source,
            "confidence": self.confidence,
            "overlap": self.overlap,
            "residual": self.residual,
            "seconds": self.seconds,
            "estimate_translation": self.estimate_translation,
            "estimate_rotation": self.estimate_rotation,
        }


def verify_candidates(
    frames: FrameSource,
    candidates: Iterable[tuple[int, int] | LoopCandidate],
    method: PairwiseMethod,
    poses: np.ndarray | None,
    config: LoopConfig,
    keyframe_ids: np.ndarray | list[int] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[LoopEdge]:
    """Register each candidate (i, j) and keep it only if the pose passes the geometric checks.

    frames: a ``Sequence`` or a function returning the ``Frame`` of a frame index. candidates: (i, j)
    frame-index pairs or ``LoopCandidate`` s; each is registered as ``method.register(frame_i, frame_j)``
    (through ``register_many`` in batches of ``config.batch_size``). poses: (N, 4, 4) current
    ``T_world_cam`` estimate of the frames in ``keyframe_ids`` (None: indexed by frame index), or None;
    it feeds the estimate-disagreement numbers and their optional thresholds and, with
    ``config.guess_from_estimate``, the guesses of a method that takes them. Returns one
    ``LoopEdge`` per candidate, in order; ``accepted`` ones are the loops for the pose graph.

    Checks: success, ``confidence >= min_confidence``, ``depth_overlap`` with ``overlap >= min_overlap``
    and ``residual <= max_residual``, and, where set, the disagreement with the current estimate.
    """
    items = [c if isinstance(c, LoopCandidate) else LoopCandidate(int(c[0]), int(c[1]), "") for c in candidates]
    lookup = _pose_lookup(poses, keyframe_ids)
    get = _frame_cache(frames)
    edges: list[LoopEdge] = []
    step = max(int(config.batch_size), 1)
    for start in range(0, len(items), step):
        batch = items[start : start + step]
        pairs = [(get(c.i), get(c.j)) for c in batch]
        t0 = time.perf_counter()
        results = _register_batch(method, pairs, batch, lookup, config)
        batch_seconds = (time.perf_counter() - t0) / len(batch)
        for cand, (fi, fj), result in zip(batch, pairs, results, strict=True):
            edges.append(_check(cand, fi, fj, result, lookup, config, batch_seconds))
        if progress is not None:
            progress(len(edges), len(items))
    _log_summary(edges)
    return edges


def _register_batch(
    method: PairwiseMethod,
    pairs: list[tuple[Frame, Frame]],
    batch: list[LoopCandidate],
    lookup: Callable[[int], np.ndarray | None],
    config: LoopConfig,
) -> list[PairResult]:
    """Register the pairs; with ``config.guess_from_estimate`` and a method that takes guesses
    (``RefinedRegistration.estimate_many``), the current estimate's relative pose of each candidate is its
    guess, refined where the method's own pose fails."""
    estimate_many = getattr(method, "estimate_many", None)
    if not (config.guess_from_estimate and callable(estimate_many)):
        return register_many(method, pairs)
    inits: list[np.ndarray | None] = []
    for cand in batch:
        pose_i, pose_j = lookup(cand.i), lookup(cand.j)
        inits.append(relative_pose(pose_i, pose_j) if pose_i is not None and pose_j is not None else None)
    return [e.result for e in estimate_many(pairs, inits)]


def _check(
    cand: LoopCandidate,
    frame_i: Frame,
    frame_j: Frame,
    result: PairResult,
    lookup: Callable[[int], np.ndarray | None],
    config: LoopConfig,
    register_seconds: float,
) -> LoopEdge:
    """The ``LoopEdge`` of one registered candidate, with every failed check listed in ``reason``."""
    t0 = time.perf_counter()
    seconds = result.seconds if result.seconds > 0 else register_seconds
    if not result.success:
        reason = f"registration failed: {result.reason}"
        return LoopEdge(cand.i, cand.j, np.eye(4), np.zeros((6, 6)), False, reason, source=cand.source, seconds=seconds)
    T = np.asarray(result.T_a_b, dtype=np.float64)
    ov = depth_overlap(frame_i, frame_j, T, config.depth_tolerance, config.depth_tolerance_rel, config.overlap_stride)
    d_t, d_r = _estimate_disagreement(T, lookup(cand.i), lookup(cand.j))
    failed = []
    if result.confidence < config.min_confidence:
        failed.append(f"confidence {result.confidence:.3f} < {config.min_confidence}")
    if ov.overlap < config.min_overlap:
        failed.append(f"overlap {ov.overlap:.3f} < {config.min_overlap}")
    if not ov.residual <= config.max_residual:
        failed.append(f"residual {ov.residual:.4f} m > {config.max_residual}")
    if config.max_estimate_translation > 0 and d_t > config.max_estimate_translation:
        failed.append(f"{d_t:.3f} m from the estimate > {config.max_estimate_translation}")
    if config.max_estimate_rotation_deg > 0 and d_r > config.max_estimate_rotation_deg:
        failed.append(f"{d_r:.2f} deg from the estimate > {config.max_estimate_rotation_deg}")
    return LoopEdge(
        i=cand.i,
        j=cand.j,
        T_i_j=T,
        information=_information(result.information, ov, T),
        accepted=not failed,
        reason="; ".join(failed),
        confidence=float(result.confidence),
        overlap=ov.overlap,
        residual=ov.residual,
        source=cand.source,
        seconds=seconds + time.perf_counter() - t0,
        estimate_translation=d_t,
        estimate_rotation=d_r,
    )


def _information(method_information: np.ndarray, overlap: OverlapResult, T_i_j: np.ndarray) -> np.ndarray:
    """(6, 6) information of ``T_i_j``: the method's when symmetric positive definite, else the overlap's
    point-to-point correspondences' (``correspondence_information``), else zeros."""
    if positive_definite(method_information):
        return 0.5 * (method_information + method_information.T)
    if overlap.n_agree >= 3:
        info, _ = correspondence_information(overlap.points_i, overlap.points_j, T_i_j)
        if positive_definite(info):
            return 0.5 * (info + info.T)
    return np.zeros((6, 6))


def positive_definite(M: np.ndarray, tol: float = 0.0) -> bool:
    """Whether M is a finite (6, 6) matrix whose symmetric part has all eigenvalues above ``tol``."""
    M = np.asarray(M, dtype=np.float64)
    if M.shape != (6, 6) or not np.all(np.isfinite(M)):
        return False
    return bool(np.linalg.eigvalsh(0.5 * (M + M.T))[0] > tol)


def _estimate_disagreement(
    T_i_j: np.ndarray, pose_i: np.ndarray | None, pose_j: np.ndarray | None
) -> tuple[float, float]:
    """(metres, degrees) between ``T_i_j`` and the relative pose of the current estimate; NaN without it."""
    if pose_i is None or pose_j is None:
        return float("nan"), float("nan")
    delta = invert_pose(relative_pose(pose_i, pose_j)) @ T_i_j
    return float(np.linalg.norm(delta[:3, 3])), float(rotation_angle_deg(delta[:3, :3]))


def _pose_lookup(poses: np.ndarray | None, keyframe_ids: np.ndarray | list[int] | None) -> Callable[[int], Any]:
    """Frame index -> (4, 4) ``T_world_cam`` of the current estimate, or None where unknown."""
    if poses is None:
        return lambda _: None
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    ids = np.arange(len(poses)) if keyframe_ids is None else np.asarray(keyframe_ids, dtype=np.int64)
    if len(ids) != len(poses):
        raise ValueError(f"{len(poses)} poses for {len(ids)} keyframe ids")
    table = {int(f): k for k, f in enumerate(ids)}
    return lambda f: poses[table[f]] if f in table else None


def _frame_cache(frames: FrameSource, size: int = 32) -> Callable[[int], Frame]:
    """A getter of frames by frame index that keeps the ``size`` most recently used ones decoded."""
    load = frames.__getitem__ if isinstance(frames, Sequence) else frames
    cache: OrderedDict[int, Frame] = OrderedDict()

    def get(index: int) -> Frame:
        if index in cache:
            cache.move_to_end(index)
            return cache[index]
        frame = load(int(index))
        cache[index] = frame
        if len(cache) > size:
            cache.popitem(last=False)
        return frame

    return get


def _log_summary(edges: list[LoopEdge]) -> None:
    kept = sum(e.accepted for e in edges)
    mean = np.mean([e.seconds for e in edges]) if edges else 0.0
    logger.info("loop verification: %d of %d candidates kept (%.3f s per candidate)", kept, len(edges), mean)
    for e in edges:
        if not e.accepted:
            logger.debug("loop %d-%d rejected: %s", e.i, e.j, e.reason)
