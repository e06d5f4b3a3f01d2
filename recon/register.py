"""The register stage: keyframes, pairwise edges between them, and the motion of the frames in between.

``register_sequence`` picks keyframes (every N frames, or when the motion tracked by RGB-D odometry
since the last one is large enough), registers each keyframe to the previous one (and, optionally, to the
one before that: skip edges) with a pairwise method, refines each pose with the stages of
``register.refine_method`` (Open3D tensor RGB-D odometry and/or ICP, ``refine_pose``) initialised from it
(``RefinedRegistration``), and checks it geometrically (depth agreement). Where the base pose fails, the
constant-velocity motion guess is refined and checked instead. A pair that fails is bridged by a weak
constant-velocity edge; a long run of failures ends a segment. The result holds the keyframes, the edges
with their information matrices and quality scores, the chained initial poses, an appearance descriptor
per keyframe (for loop candidates) and, where tracked, each non-keyframe's pose relative to its keyframe.

Conventions (``recon.types``): poses are ``T_world_cam`` (camera-to-world, metres); an edge ``T_i_j`` maps
points of camera j into camera i; information matrices are (6, 6), ordered (rotation, translation), for a
perturbation on the left of the pose.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
import open3d as o3d

from recon.config import LoopConfig, RegisterConfig
from recon.errors import ConfigError, InputError
from recon.geometry import backproject, invert_pose, make_pose, nearest_indices, rotation_angle_deg, so3_exp, so3_log
from recon.loops import appearance_descriptor, depth_overlap, positive_definite
from recon.pairwise.base import PairwiseMethod, PairwiseMethodBase, correspondence_information, register_many
from recon.tsdf import TsdfVolume
from recon.types import Frame, Intrinsics, PairResult, Sequence

__all__ = [
    "EdgeEstimate",
    "FrameCache",
    "RefinedRegistration",
    "Refinement",
    "RegisterResult",
    "RegisteredEdge",
    "edge_information",
    "refine_pose",
    "register_sequence",
    "scale_motion",
]

logger = logging.getLogger(__name__)

FrameGetter = Callable[[int], "Frame | None"]
"""Frame index -> decoded ``Frame``, or None where the frame cannot be decoded."""

ProgressCallback = Callable[[int, int], None]

EDGE_ORIGINS = ("odometry", "skip", "bridge")
"""``odometry``: keyframes k-1, k; ``skip``: k-2, k; ``bridge``: a constant-velocity stand-in for a failed k-1, k."""


# ------------------------------------------------------------------------------------------------ frames


class FrameCache:
    """Decoded frames of a sequence by index, the ``capacity`` most recently used kept (LRU).

    ``get(i)`` returns None (and records the reason in ``unreadable``) for a frame whose images cannot
    be decoded, so that one corrupt file is reported rather than fatal. ``decodes`` counts decodes.
    """

    def __init__(self, sequence: Sequence, capacity: int = 32) -> None:
        self.sequence = sequence
        self.capacity = max(int(capacity), 1)
        self._cache: OrderedDict[int, Frame | None] = OrderedDict()
        self.decodes = 0
        self.unreadable: dict[int, str] = {}

    def __call__(self, index: int) -> Frame | None:
        return self.get(index)

    def get(self, index: int) -> Frame | None:
        index = int(index)
        if index in self._cache:
            self._cache.move_to_end(index)
            return self._cache[index]
        self.decodes += 1
        try:
            frame: Frame | None = self.sequence[index]
        except InputError as exc:
            logger.warning("frame %d cannot be read: %s", index, exc)
            self.unreadable[index] = str(exc)
            frame = None
        self._cache[index] = frame
        if len(self._cache) > self.capacity:
            self._cache.popitem(last=False)
        return frame

    def require(self, index: int) -> Frame:
        """``get`` for a frame known to be readable (InputError otherwise)."""
        frame = self.get(index)
        if frame is None:
            raise InputError(self.sequence.source or self.sequence.name, f"frame {index} cannot be read")
        return frame


def valid_depth_pixels(frame: Frame | None, depth_max: float = np.inf) -> int:
    """Pixels with finite depth in (0, depth_max] metres; 0 for a missing frame."""
    if frame is None:
        return 0
    d = frame.depth
    return int(np.count_nonzero(np.isfinite(d) & (d > 0) & (d <= depth_max)))


# ---------------------------------------------------------------------------------------- refinement


@dataclass
class Refinement:
    """RGB-D odometry of frame b onto frame a from an initial pose.

    T_a_b: (4, 4) the refined pose (points of b into a; the initial pose when not ``accepted``).
    fitness: the last stage's inlier fraction: of b's valid depth pixels (odometry) or of b's downsampled
    cloud points (ICP) with a correspondence. moved_m / moved_deg: how far
    the refinement moved the initial pose. reason: why it was not accepted ('' when it was).
    """

    T_a_b: np.ndarray
    accepted: bool
    fitness: float = 0.0
    moved_m: float = float("nan")
    moved_deg: float = float("nan")
    reason: str = ""
    seconds: float = 0.0


_ODOMETRY_METHODS = {
    "point-to-plane": o3d.t.pipelines.odometry.Method.PointToPlane,
    "hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
}
"""Refinement stages by Open3D tensor multi-scale RGB-D odometry (image pyramids of ``refine_width``)."""

_ICP_METHODS = ("icp", "colored-icp")
"""Refinement stages by Open3D tensor multi-scale ICP on voxel-downsampled clouds (``refine_icp_voxels``):
point-to-plane, or coloured ICP (Park et al. 2017, Open3D's reconstruction system's refinement)."""

REFINE_STAGES = (*_ODOMETRY_METHODS, *_ICP_METHODS)


def refine_stages(method: str) -> list[str]:
    """The stages of a ``register.refine_method`` such as ``point-to-plane+icp`` (run in order); ConfigError
    when a stage is unknown."""
    stages = [m.strip() for m in str(method).split("+") if m.strip()]
    bad = [m for m in stages if m not in REFINE_STAGES]
    if not stages or bad:
        raise ConfigError(f"register.refine_method: {method!r} must be one or more of {REFINE_STAGES} joined by '+'")
    return stages


def _subsample(frame: Frame, scale: float, depth_max: float) -> tuple[np.ndarray, np.ndarray, Any]:
    """(colour (h, w, 3) uint8, depth (h, w) float32 metres with 0 invalid, Intrinsics) of a frame at ``scale``.

    Depth is subsampled at the nearest pixel (averaging would invent depths at edges), colour area-averaged;
    the intrinsics follow ``Intrinsics.scaled`` (pixel centres at integer coordinates).
    """
    color, depth, intr = frame.color, np.asarray(frame.depth, dtype=np.float32), frame.intrinsics
    h0, w0 = depth.shape
    if scale != 1.0:
        w, h = max(int(round(w0 * scale)), 8), max(int(round(h0 * scale)), 8)
        depth = depth[np.ix_(nearest_indices(h0, h), nearest_indices(w0, w))]
        color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
        intr = intr.scaled(w, h)
    depth = np.where(np.isfinite(depth) & (depth > 0) & (depth <= depth_max), depth, np.float32(0.0))
    return color, depth, intr


def _odometry_image(frame: Frame, scale: float, depth_max: float) -> tuple[o3d.t.geometry.RGBDImage, np.ndarray, float]:
    """(Open3D RGBD image, K (3, 3), fraction of valid depth pixels) of a frame at ``scale`` (``_subsample``)."""
    color, depth, intr = _subsample(frame, scale, depth_max)
    valid = float(np.count_nonzero(depth)) / depth.size
    image = o3d.t.geometry.RGBDImage(
        o3d.t.geometry.Image(np.ascontiguousarray(color)),
        o3d.t.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
    )
    return image, intr.K, valid


class _CloudCache:
    """Voxel-downsampled point clouds (normals, colours; colour gradients for coloured ICP) of recent frames.

    A keyframe takes part in several edges (odometry, skip, loops), so its clouds are built once. Keyed by the
    frame's index and checked by identity, so a different ``Frame`` with the same index is rebuilt.
    """

    def __init__(self, capacity: int = 8) -> None:
        self.capacity = capacity
        self._entries: OrderedDict[int, tuple[Frame, dict[tuple[float, ...], o3d.t.geometry.PointCloud]]] = (
            OrderedDict()
        )

    def get(self, frame: Frame, config: RegisterConfig, voxel: float, colored: bool) -> o3d.t.geometry.PointCloud:
        """The cloud of ``frame`` (camera coordinates, metres) at voxel size ``voxel`` metres."""
        entry = self._entries.get(frame.index)
        if entry is None or entry[0] is not frame:
            entry = (frame, {})
            self._entries[frame.index] = entry
        self._entries.move_to_end(frame.index)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)
        key = (float(voxel), float(config.refine_icp_width), float(config.refine_depth_max), float(colored))
        if key not in entry[1]:
            entry[1][key] = _make_cloud(frame, config, voxel, colored)
        return entry[1][key]


def _make_cloud(frame: Frame, config: RegisterConfig, voxel: float, colored: bool) -> o3d.t.geometry.PointCloud:
    """Frame's depth at ``refine_icp_width`` back-projected, voxel-downsampled, with normals (oriented towards the
    camera), colours in [0, 1] and, when ``colored``, colour gradients (for coloured ICP)."""
    scale = min(1.0, config.refine_icp_width / frame.depth.shape[1])
    color, depth, intr = _subsample(frame, scale, config.refine_depth_max)
    points, flat = backproject(depth, intr)
    colors = color.reshape(-1, 3)[flat].astype(np.float32) / 255.0
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.astype(np.float32)))
    cloud.point.colors = o3d.core.Tensor(colors)
    if len(points) == 0:
        return cloud
    cloud = cloud.voxel_down_sample(float(voxel))
    radius = 2.5 * float(voxel)
    cloud.estimate_normals(max_nn=30, radius=radius)
    cloud.orient_normals_towards_camera_location(o3d.core.Tensor(np.zeros(3, dtype=np.float32)))
    if colored:
        cloud.estimate_color_gradients(max_nn=30, radius=radius)
    return cloud


_CLOUDS = _CloudCache()


def pair_depth_max(frame_a: Frame, frame_b: Frame, config: RegisterConfig) -> float:
    """The odometry's depth limit for a pair, metres: ``refine_depth_max``, raised to the
    ``refine_depth_keep`` quantile of either frame's valid depth where that lies beyond it (a scene mostly
    farther than the limit), at most to ``refine_depth_max_far``."""
    limit = config.refine_depth_max
    if config.refine_depth_keep > 0:
        for frame in (frame_a, frame_b):
            depth = np.asarray(frame.depth)[::8, ::8]
            valid = depth[np.isfinite(depth) & (depth > 0)]
            if len(valid):
                limit = max(limit, float(np.quantile(valid, config.refine_depth_keep)))
    return min(limit, max(config.refine_depth_max, config.refine_depth_max_far))


def _odometry_stage(
    frame_a: Frame, frame_b: Frame, init: np.ndarray, method: str, config: RegisterConfig
) -> tuple[np.ndarray, float, str]:
    """(T_a_b, inlier fraction of b's valid depth pixels, error message or '') of tensor RGB-D odometry."""
    scale = min(1.0, config.refine_width / frame_b.depth.shape[1])
    depth_max = pair_depth_max(frame_a, frame_b, config)
    source, K, valid_b = _odometry_image(frame_b, scale, depth_max)
    target, _, _ = _odometry_image(frame_a, scale, depth_max)
    if valid_b <= 0:
        return init, 0.0, "frame b has no valid depth"
    criteria = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(int(n)) for n in config.refine_iterations]
    try:
        result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
            source,
            target,
            o3d.core.Tensor(K, o3d.core.float64),
            o3d.core.Tensor(init),
            1.0,
            depth_max,
            criteria,
            _ODOMETRY_METHODS[method],
            o3d.t.pipelines.odometry.OdometryLossParams(config.refine_depth_outlier, config.refine_depth_huber),
        )
    except RuntimeError as exc:  # Open3D raises on degenerate systems (too few correspondences)
        return init, 0.0, f"odometry failed: {exc}"
    T = result.transformation.numpy().astype(np.float64)
    return T, float(result.fitness) / valid_b, ""


def _icp_stage(
    frame_a: Frame, frame_b: Frame, init: np.ndarray, method: str, config: RegisterConfig
) -> tuple[np.ndarray, float, str]:
    """(T_a_b, fitness at the finest scale, error message or '') of multi-scale point-to-plane / coloured ICP.

    Frame b's cloud is the source, a's the target; at each voxel size v of ``refine_icp_voxels`` (coarse to
    fine) correspondences lie within ``refine_icp_distance`` * v metres. Fitness: the fraction of b's
    downsampled points with a correspondence at the finest scale.
    """
    reg = o3d.t.pipelines.registration
    if method == "colored-icp":
        estimation = reg.TransformationEstimationForColoredICP(float(config.refine_icp_lambda_geometric))
    else:
        estimation = reg.TransformationEstimationPointToPlane()
    T = np.asarray(init, dtype=np.float64)
    fitness = 0.0
    iterations = list(config.refine_icp_iterations)
    for level, voxel in enumerate(config.refine_icp_voxels):
        colored = method == "colored-icp"
        source, target = _CLOUDS.get(frame_b, config, voxel, colored), _CLOUDS.get(frame_a, config, voxel, colored)
        if len(source.point.positions) < 10 or len(target.point.positions) < 10:
            return init, 0.0, f"too few points at voxel {voxel} m"
        n_iter = int(iterations[min(level, len(iterations) - 1)])
        criteria = reg.ICPConvergenceCriteria(1e-6, 1e-6, n_iter)
        try:
            result = reg.icp(
                source,
                target,
                float(config.refine_icp_distance * voxel),
                o3d.core.Tensor(T),
                estimation,
                criteria,
            )
        except RuntimeError as exc:
            return init, 0.0, f"ICP failed: {exc}"
        T = result.transformation.numpy().astype(np.float64)
        fitness = float(result.fitness)
    return T, fitness, ""


def refine_pose(
    frame_a: Frame,
    frame_b: Frame,
    init_T_a_b: np.ndarray,
    config: RegisterConfig,
    bounds: tuple[float, float] | None = None,
) -> Refinement:
    """Refine ``T_a_b`` (points of b into a) from ``init_T_a_b`` with the stages of ``config.refine_method``.

    Each stage (``refine_stages``) starts from the previous one's pose: Open3D tensor multi-scale RGB-D
    odometry (``hybrid``, ``point-to-plane``) or multi-scale ICP (``icp``, ``colored-icp``). Frame b is Open3D's
    source and a its target, so Open3D's source-to-target transformation is ``T_a_b``. Accepted when the last
    stage's inlier fraction reaches ``config.refine_min_fitness`` and the pose moved by at most
    ``bounds`` = (metres, degrees) from the initial one (default ``refine_max_translation``,
    ``refine_max_rotation_deg``).
    """
    start = time.perf_counter()
    init = np.asarray(init_T_a_b, dtype=np.float64)
    max_m, max_deg = bounds if bounds is not None else (config.refine_max_translation, config.refine_max_rotation_deg)
    T, fitness = init, 0.0
    for stage in refine_stages(config.refine_method):
        if stage in _ODOMETRY_METHODS:
            T, fitness, error = _odometry_stage(frame_a, frame_b, T, stage, config)
        else:
            T, fitness, error = _icp_stage(frame_a, frame_b, T, stage, config)
        if error:
            return Refinement(init, False, reason=error, seconds=time.perf_counter() - start)
        if not np.all(np.isfinite(T)):
            return Refinement(
                init, False, reason=f"{stage} returned a non-finite pose", seconds=time.perf_counter() - start
            )
    seconds = time.perf_counter() - start
    delta = invert_pose(init) @ T
    moved_m, moved_deg = float(np.linalg.norm(delta[:3, 3])), float(rotation_angle_deg(delta[:3, :3]))
    problems = []
    if fitness < config.refine_min_fitness:
        problems.append(f"inlier fraction {fitness:.3f} < {config.refine_min_fitness}")
    if moved_m > max_m:
        problems.append(f"moved {moved_m:.3f} m > {max_m}")
    if moved_deg > max_deg:
        problems.append(f"moved {moved_deg:.2f} deg > {max_deg}")
    if problems:
        return Refinement(
            init, False, fitness, moved_m, moved_deg, "refinement rejected: " + "; ".join(problems), seconds
        )
    return Refinement(T, True, fitness, moved_m, moved_deg, "", seconds)


def edge_information(points_i: np.ndarray, points_j: np.ndarray, T_i_j: np.ndarray, sigma: float) -> np.ndarray:
    """(6, 6) information of ``T_i_j`` (rotation, translation; left perturbation) with translation sigma ``sigma``.

    points_i, points_j: (N, 3) agreeing depth points of the two cameras, metres. The mean point-to-point
    J^T J over the points (its translation block is the identity; its rotation block grows with the
    points' spread) divided by ``sigma^2`` (metres): the shape comes from the geometry, the scale from a
    calibrated per-edge noise, not from the point count (thousands of pixels are not independent
    measurements of a pose, and counting them as such would make every edge absurdly certain).
    """
    n = len(points_i)
    if n < 3:
        return np.zeros((6, 6))
    info, s = correspondence_information(points_i, points_j, T_i_j)
    mean = info * s**2 / n
    out = mean / sigma**2
    return 0.5 * (out + out.T)


@dataclass
class EdgeEstimate:
    """A registered, refined and checked pair: ``result`` (a ``PairResult``, ``T_a_b``) plus how it came about.

    refined: the odometry refinement was accepted. fallback: the base method failed and the pose came from
    refining the caller's initial guess. quality: depth overlap (fraction of b's depth agreeing with a's)
    under the final pose, in [0, 1]; residual: median depth disagreement, metres. base_confidence: the
    base method's. refine_fitness: the odometry inlier fraction (NaN when not run).
    """

    result: PairResult
    refined: bool = False
    fallback: bool = False
    quality: float = 0.0
    residual: float = float("nan")
    base_confidence: float = 0.0
    refine_fitness: float = float("nan")
    refine_reason: str = ""

    @property
    def success(self) -> bool:
        return self.result.success


class RefinedRegistration(PairwiseMethodBase):
    """A pairwise method wrapped with geometric refinement, a depth-agreement check and calibrated information.

    For each pair: the base method's ``T_a_b``; then, with ``config.refine``, tensor RGB-D odometry from it
    (``refine_pose``), kept when accepted; then ``depth_overlap`` under the final pose must reach
    ``config.min_overlap`` with a median residual at most ``config.max_residual``. The information matrix is
    ``edge_information`` of the agreeing points with sigma ``config.sigma_translation`` (refined) or
    ``config.sigma_translation_unrefined``, so every edge, odometry or loop, has the same noise model.
    The confidence is the odometry inlier fraction where refined, else the base method's.
    """

    name = "refined"

    def __init__(self, base: PairwiseMethod, config: RegisterConfig, loop_config: LoopConfig | None = None) -> None:
        self.base = base
        self.config = config
        loops = loop_config if loop_config is not None else LoopConfig()
        self.tolerance, self.tolerance_rel = loops.depth_tolerance, loops.depth_tolerance_rel
        self.name = f"{getattr(base, 'name', 'method')}+refine" if config.refine else getattr(base, "name", "method")

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        return self.estimate_many([(frame_a, frame_b)])[0].result

    def register_many(self, pairs: list[tuple[Frame, Frame]]) -> list[PairResult]:
        return [e.result for e in self.estimate_many(pairs)]

    def estimate_many(
        self, pairs: list[tuple[Frame, Frame]], inits: list[np.ndarray | None] | None = None
    ) -> list[EdgeEstimate]:
        """One ``EdgeEstimate`` per (frame_a, frame_b); ``inits`` (optional, per pair) are guesses of ``T_a_b``
        refined when the base method fails (e.g. constant velocity for consecutive keyframes)."""
        bases = register_many(self.base, pairs) if pairs else []
        guesses = inits if inits is not None else [None] * len(pairs)
        return [self._finish(a, b, r, g) for (a, b), r, g in zip(pairs, bases, guesses, strict=True)]

    def _finish(self, frame_a: Frame, frame_b: Frame, base: PairResult, guess: np.ndarray | None) -> EdgeEstimate:
        """Refine and check the base method's pose; where that fails, refine and check ``guess`` instead.

        The base pose is refined within the tight ``refine_max_*`` bounds (it should already be close). When
        its refinement is rejected, or its pose fails the geometric check, and a guess is given, the guess is
        refined within the looser ``refine_guess_max_*`` bounds (a motion guess can be several centimetres
        off) and, when accepted and it passes the check, used instead (``fallback``).
        """
        start = time.perf_counter()
        cfg = self.config
        first = self._attempt(frame_a, frame_b, base.T_a_b if base.success else None, False)
        best, second = first, None
        if guess is not None and cfg.refine and not (first.passed and first.refined):
            second = self._attempt(frame_a, frame_b, guess, True)
            if second.passed and second.refined:
                best = second
        extra = {
            "base_confidence": float(base.confidence),
            "refine_fitness": best.fitness,
            "refine_reason": best.refine_reason,
        }
        seconds = base.seconds + time.perf_counter() - start
        if best.T is None or not best.passed:
            reason = (base.reason or "registration failed") if best.T is None else best.check_reason
            if first.refine_reason and best.T is not None:
                reason += f"; {first.refine_reason}"
            if second is not None:
                reason += f"; from the motion guess: {second.refine_reason or second.check_reason}"
            return EdgeEstimate(
                PairResult.failed(reason, seconds), quality=best.quality, residual=best.residual, **extra
            )
        T = best.T
        ov = best.overlap
        assert ov is not None
        sigma = cfg.sigma_translation if best.refined else cfg.sigma_translation_unrefined
        info = edge_information(ov.points_i, ov.points_j, T, sigma)
        if not positive_definite(info, tol=1e-9):
            return EdgeEstimate(
                PairResult.failed("degenerate geometry (information not positive definite)", seconds),
                quality=ov.overlap,
                residual=ov.residual,
                **extra,
            )
        confidence = best.fitness if best.refined else float(base.confidence)
        result = PairResult(
            T_a_b=T,
            success=True,
            confidence=float(np.clip(confidence, 0.0, 1.0)),
            information=info,
            seconds=base.seconds + time.perf_counter() - start,
        )
        return EdgeEstimate(result, best.refined, best.from_guess, ov.overlap, ov.residual, **extra)

    def _attempt(self, frame_a: Frame, frame_b: Frame, start_pose: np.ndarray | None, from_guess: bool) -> _Attempt:
        """Refine ``start_pose`` (when refinement is on) and run the geometric check on the result."""
        cfg = self.config
        out = _Attempt(from_guess=from_guess)
        if start_pose is None:
            return out
        T = np.asarray(start_pose, dtype=np.float64)
        if cfg.refine:
            bounds = (cfg.refine_guess_max_translation, cfg.refine_guess_max_rotation_deg) if from_guess else None
            ref = refine_pose(frame_a, frame_b, T, cfg, bounds=bounds)
            out.fitness, out.refine_reason = ref.fitness, ref.reason
            if ref.accepted:
                T, out.refined = ref.T_a_b, True
            elif from_guess:
                return out  # an unrefined guess is no measurement
        out.T = T
        ov, out.check_reason = self.check(frame_a, frame_b, T)
        out.overlap, out.quality, out.residual = ov, ov.overlap, ov.residual
        out.passed = not out.check_reason
        return out

    def check(self, frame_a: Frame, frame_b: Frame, T_a_b: np.ndarray) -> tuple[Any, str]:
        """(``depth_overlap`` of b in a under ``T_a_b``, why it fails the geometric check or '' when it passes)."""
        cfg = self.config
        ov = depth_overlap(frame_a, frame_b, T_a_b, self.tolerance, self.tolerance_rel, cfg.overlap_stride)
        problems = []
        if ov.overlap < cfg.min_overlap:
            problems.append(f"depth overlap {ov.overlap:.3f} < {cfg.min_overlap}")
        if not ov.residual <= cfg.max_residual:
            problems.append(f"depth residual {ov.residual:.4f} m > {cfg.max_residual}")
        return ov, ("geometric check: " + "; ".join(problems) if problems else "")


@dataclass
class _Attempt:
    """One pose hypothesis of ``RefinedRegistration._finish``: its refinement and geometric check."""

    from_guess: bool
    T: np.ndarray | None = None
    refined: bool = False
    fitness: float = float("nan")
    refine_reason: str = ""
    passed: bool = False
    check_reason: str = ""
    overlap: Any = None
    quality: float = 0.0
    residual: float = float("nan")


# ------------------------------------------------------------------------------------------- results


@dataclass
class RegisteredEdge:
    """An edge between keyframes with frame indices i < j.

    T_i_j: (4, 4) maps points of camera j into camera i. information: (6, 6), (rotation, translation), left
    perturbation. origin: one of ``EDGE_ORIGINS``. refined: odometry refinement accepted. confidence,
    quality (depth overlap in [0, 1]; 0 for bridges), residual (metres; NaN for bridges).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray
    origin: str
    refined: bool = False
    confidence: float = 0.0
    quality: float = 0.0
    residual: float = float("nan")


@dataclass
class RegisterResult:
    """The register stage's output.

    keyframes: (K,) frame indices, increasing. segment: (K,) segment number of each keyframe (0, 1, ...; a new
    segment starts where tracking was lost for good). initial_poses: (K, 4, 4) chained ``T_world_cam`` per
    keyframe, each segment's first keyframe at the identity. edges: successful and bridge edges.
    descriptors: (K, D) float32 appearance descriptors (``recon.loops.appearance_descriptor``).
    frame_status: (N,) int8 per frame: 1 usable depth, 0 no usable depth or unreadable, -1 not examined.
    tracked_frames, tracked_anchor, tracked_relative: (M,), (M,), (M, 4, 4): frames whose pose relative to keyframe
    frame ``tracked_anchor`` was measured by odometry, ``T_anchor_frame``. failures: report entries (dicts).
    counts: attempted / failed pairs per origin. seconds: time per part.
    """

    keyframes: np.ndarray
    segment: np.ndarray
    initial_poses: np.ndarray
    edges: list[RegisteredEdge]
    descriptors: np.ndarray
    frame_status: np.ndarray
    tracked_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tracked_anchor: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tracked_relative: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    failures: list[dict[str, Any]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for an ``.npz`` (no pickled objects)."""
        e = self.edges
        return {
            "keyframes": np.asarray(self.keyframes, dtype=np.int64),
            "segment": np.asarray(self.segment, dtype=np.int64),
            "initial_poses": np.asarray(self.initial_poses, dtype=np.float64).reshape(-1, 4, 4),
            "descriptors": np.asarray(self.descriptors, dtype=np.float32),
            "frame_status": np.asarray(self.frame_status, dtype=np.int8),
            "edge_i": np.array([x.i for x in e], dtype=np.int64),
            "edge_j": np.array([x.j for x in e], dtype=np.int64),
            "edge_T": np.array([x.T_i_j for x in e], dtype=np.float64).reshape(-1, 4, 4),
            "edge_information": np.array([x.information for x in e], dtype=np.float64).reshape(-1, 6, 6),
            "edge_origin": np.array([x.origin for x in e], dtype="<U16"),
            "edge_refined": np.array([x.refined for x in e], dtype=bool),
            "edge_confidence": np.array([x.confidence for x in e], dtype=np.float64),
            "edge_quality": np.array([x.quality for x in e], dtype=np.float64),
            "edge_residual": np.array([x.residual for x in e], dtype=np.float64),
            "tracked_frames": np.asarray(self.tracked_frames, dtype=np.int64),
            "tracked_anchor": np.asarray(self.tracked_anchor, dtype=np.int64),
            "tracked_relative": np.asarray(self.tracked_relative, dtype=np.float64).reshape(-1, 4, 4),
        }

    def to_meta(self) -> dict[str, Any]:
        """The JSON part: failures, counts, timings."""
        return {"failures": self.failures, "counts": self.counts, "seconds": self.seconds}

    @classmethod
    def from_record(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> RegisterResult:
        edges = [
            RegisteredEdge(
                int(arrays["edge_i"][k]),
                int(arrays["edge_j"][k]),
                arrays["edge_T"][k],
                arrays["edge_information"][k],
                str(arrays["edge_origin"][k]),
                bool(arrays["edge_refined"][k]),
                float(arrays["edge_confidence"][k]),
                float(arrays["edge_quality"][k]),
                float(arrays["edge_residual"][k]),
            )
            for k in range(len(arrays["edge_i"]))
        ]
        return cls(
            keyframes=arrays["keyframes"],
            segment=arrays["segment"],
            initial_poses=arrays["initial_poses"],
            edges=edges,
            descriptors=arrays["descriptors"],
            frame_status=arrays["frame_status"],
            tracked_frames=arrays["tracked_frames"],
            tracked_anchor=arrays["tracked_anchor"],
            tracked_relative=arrays["tracked_relative"],
            failures=list(meta.get("failures", [])),
            counts=dict(meta.get("counts", {})),
            seconds=dict(meta.get("seconds", {})),
        )

    def segment_keyframes(self, label: int) -> np.ndarray:
        """(K_s,) positions (into ``keyframes``) of segment ``label``'s keyframes."""
        return np.flatnonzero(np.asarray(self.segment) == label)


# ---------------------------------------------------------------------------------------- the stage


def scale_motion(T: np.ndarray, s: float) -> np.ndarray:
    """``T`` (4, 4) scaled to ``s`` times its motion: rotation angle and translation times ``s``."""
    return make_pose(so3_exp(s * so3_log(T[:3, :3])), s * T[:3, 3])


def _check_config(config: RegisterConfig) -> None:
    if config.keyframe_policy not in ("every_n", "motion"):
        raise ConfigError(f"register.keyframe_policy: {config.keyframe_policy!r} is not one of ('every_n', 'motion')")
    if config.intermediate not in ("interpolate", "odometry"):
        raise ConfigError(f"register.intermediate: {config.intermediate!r} is not one of ('interpolate', 'odometry')")
    if config.keyframe_every < 1 or config.keyframe_max_gap < 1:
        raise ConfigError("register.keyframe_every and register.keyframe_max_gap must be >= 1")
    refine_stages(config.refine_method)
    refine_stages(config.model_method)
    if not config.refine_icp_voxels or min(config.refine_icp_voxels) <= 0 or config.refine_icp_distance <= 0:
        raise ConfigError("register.refine_icp_voxels must be non-empty and positive, refine_icp_distance > 0")
    if config.refine_width < 16 or not config.refine_iterations:
        raise ConfigError("register.refine_width must be >= 16 and register.refine_iterations non-empty")
    if min(config.sigma_translation, config.sigma_translation_unrefined, config.bridge_sigma_translation) <= 0:
        raise ConfigError("register sigmas must be > 0")
    if config.bridge_sigma_rotation_deg <= 0 or config.overlap_stride < 1:
        raise ConfigError("register.bridge_sigma_rotation_deg must be > 0 and register.overlap_stride >= 1")


class _Selector:
    """Yields keyframes (frame index, Frame) in order and records every examined frame's status.

    ``every_n``: the first usable frame of each window of ``keyframe_every`` frames, plus the last usable
    frame. ``motion``: tracks each frame against the current keyframe with ``refine_pose`` and starts a new
    keyframe when tracking fails, the motion or gap grows too large, or the depth overlap drops.
    """

    def __init__(self, frames: FrameGetter, n: int, config: RegisterConfig, loops: LoopConfig) -> None:
        self.frames, self.n, self.config, self.loops = frames, n, config, loops
        self.status = np.full(n, -1, dtype=np.int8)
        self.tracked: dict[int, tuple[int, np.ndarray]] = {}

    def usable(self, index: int) -> tuple[bool, Frame | None]:
        frame = self.frames(index)
        ok = valid_depth_pixels(frame) >= self.config.min_depth_pixels
        self.status[index] = 1 if ok else 0
        return ok, frame

    def __iter__(self) -> Iterator[tuple[int, Frame]]:
        if self.config.keyframe_policy == "motion":
            yield from self._by_motion()
        else:
            yield from self._every_n()

    def _every_n(self) -> Iterator[tuple[int, Frame]]:
        step, last = self.config.keyframe_every, -1
        for start in range(0, self.n, step):
            for f in range(start, min(start + step, self.n)):
                ok, frame = self.usable(f)
                if ok:
                    assert frame is not None
                    last = f
                    yield f, frame
                    break
        for f in range(self.n - 1, last, -1):  # end on the last usable frame, so no frame lies past the last keyframe
            if self.status[f] == -1:
                ok, frame = self.usable(f)
                if ok:
                    assert frame is not None
                    yield f, frame
                    return

    def _by_motion(self) -> Iterator[tuple[int, Frame]]:
        cfg = self.config
        key: tuple[int, Frame] | None = None
        last: tuple[int, Frame] | None = None
        T_prev = np.eye(4)
        for f in range(self.n):
            ok, frame = self.usable(f)
            if not ok:
                continue
            assert frame is not None
            last = (f, frame)
            if key is None or f - key[0] >= cfg.keyframe_max_gap or not self._keep(key[1], frame, T_prev, f):
                key, T_prev = (f, frame), np.eye(4)
                yield f, frame
            else:
                T_prev = self.tracked[f][1]
        if key is not None and last is not None and last[0] != key[0]:
            # End on the last usable frame, so that no frame lies past the last keyframe.
            del self.tracked[last[0]]
            yield last

    def _keep(self, key_frame: Frame, frame: Frame, T_prev: np.ndarray, f: int) -> bool:
        """Track ``frame`` against the keyframe; True (and recorded) while it stays within the thresholds."""
        cfg = self.config
        ref = refine_pose(key_frame, frame, T_prev, cfg)
        if not ref.accepted:
            return False
        T = ref.T_a_b
        if (
            np.linalg.norm(T[:3, 3]) > cfg.keyframe_translation
            or rotation_angle_deg(T[:3, :3]) > cfg.keyframe_rotation_deg
        ):
            return False
        ov = depth_overlap(key_frame, frame, T, self.loops.depth_tolerance, self.loops.depth_tolerance_rel, 8)
        if ov.overlap < cfg.keyframe_min_overlap:
            return False
        self.tracked[f] = (key_frame.index, T)
        return True


def register_sequence(
    frames: FrameGetter,
    timestamps: np.ndarray,
    method: PairwiseMethod,
    config: RegisterConfig,
    loop_config: LoopConfig | None = None,
    progress: ProgressCallback | None = None,
) -> RegisterResult:
    """Keyframes, edges between them and initial poses for a sequence of ``len(timestamps)`` frames.

    frames: frame index -> ``Frame`` (None where unreadable); called in increasing order except for the
    keyframes re-read by ``intermediate="odometry"``, so a small LRU cache (``FrameCache``) decodes each
    frame once. timestamps: (N,) seconds. method: the base pairwise method (wrapped in
    ``RefinedRegistration`` here). Raises nothing for bad frames: they are reported in ``failures``;
    ``keyframes`` is empty when no frame has usable depth (the caller decides whether that is an error).
    """
    _check_config(config)
    loops = loop_config if loop_config is not None else LoopConfig()
    start = time.perf_counter()
    n = len(timestamps)
    refined = RefinedRegistration(method, config, loops)
    selector = _Selector(frames, n, config, loops)
    track_model = config.track_model and config.refine and n >= config.model_min_sequence_frames
    builder = _GraphBuilder(refined, config, frames, track_model)
    for f, frame in selector:
        builder.add(f, frame)
        if progress is not None:
            progress(f + 1, n)
    seconds = {"keyframes_and_edges": time.perf_counter() - start}
    tracked = {**selector.tracked, **builder.tracked}
    if config.intermediate == "odometry" and config.keyframe_policy != "motion":
        t0 = time.perf_counter()
        between = _track_between(frames, builder, config, skip=set(tracked))
        builder.counts["odometry_tracked"] = len(between)
        tracked.update(between)
        seconds["intermediate_odometry"] = time.perf_counter() - t0
    # A frame tracked against a keyframe of a later segment cannot exist; keep only anchors that are keyframes.
    keyset = set(builder.keyframes)
    tracked = {f: v for f, v in sorted(tracked.items()) if v[0] in keyset}
    failures = _frame_failures(selector.status, getattr(frames, "unreadable", {})) + builder.failures
    result = RegisterResult(
        keyframes=np.array(builder.keyframes, dtype=np.int64),
        segment=np.array(builder.segments, dtype=np.int64),
        initial_poses=np.array(builder.poses, dtype=np.float64).reshape(-1, 4, 4),
        edges=builder.edges,
        descriptors=np.array(builder.descriptors, dtype=np.float32) if builder.descriptors else np.zeros((0, 0)),
        frame_status=selector.status,
        tracked_frames=np.array(list(tracked), dtype=np.int64),
        tracked_anchor=np.array([v[0] for v in tracked.values()], dtype=np.int64),
        tracked_relative=np.array([v[1] for v in tracked.values()], dtype=np.float64).reshape(-1, 4, 4),
        failures=failures,
        counts=builder.counts,
        seconds={**seconds, "total": time.perf_counter() - start},
    )
    logger.info(
        "registered %d frames: %d keyframes in %d segment(s), %d edges (%d bridges), %d failures, %.1f s",
        n,
        len(result.keyframes),
        len(set(builder.segments)),
        len(result.edges),
        builder.counts.get("bridge", 0),
        len(failures),
        result.seconds["total"],
    )
    return result


class _GraphBuilder:
    """Adds keyframes one at a time: registers them to their predecessors, chains poses, bridges, segments."""

    def __init__(
        self, method: RefinedRegistration, config: RegisterConfig, frames: FrameGetter, track_model: bool
    ) -> None:
        self.method, self.config, self.frames = method, config, frames
        self.keyframes: list[int] = []
        self.segments: list[int] = []
        self.poses: list[np.ndarray] = []
        self.descriptors: list[np.ndarray] = []
        self.edges: list[RegisteredEdge] = []
        self.failures: list[dict[str, Any]] = []
        self.counts: dict[str, int] = {
            "odometry": 0,
            "skip": 0,
            "bridge": 0,
            "odometry_failed": 0,
            "skip_failed": 0,
            "model_tracked": 0,
        }
        self.tracker = _ModelTracker(config) if track_model else None
        self.tracked: dict[int, tuple[int, np.ndarray]] = {}  # frames between keyframes tracked against the model
        self.window: list[Frame] = []  # the last two keyframes
        self.last_motion: tuple[np.ndarray, int] | None = None  # (T_{k-1}_k, frame gap) of the last good pair
        self.last_linked = 0

    def add(self, f: int, frame: Frame) -> None:
        self.descriptors.append(appearance_descriptor(frame))
        if not self.keyframes:
            self._start_segment(f, frame, 0)
            return
        prev = self.window[-1]
        segment = self.segments[-1]
        guess = self._constant_velocity(f - prev.index)
        first = self.window[0]
        with_skip = self.config.skip_edges and len(self.window) == 2 and self.segments[-2] == segment
        skip: EdgeEstimate | None = None
        if self.tracker is None and with_skip:  # both pairs in one batch of the base method
            consecutive, skip = self.method.estimate_many([(prev, frame), (first, frame)], [guess, None])
        else:
            consecutive = self.method.estimate_many([(prev, frame)], [guess])[0]
        if self.tracker is not None:
            consecutive, modelled = self._track_model(prev, frame, consecutive)
            if with_skip and not modelled:
                # Beside a model-tracked edge a frame-to-frame skip edge is a weaker measurement of the same
                # motion that pulls against it (RedKitchen with model tracking: 3.29 cm with skip edges, 2.91
                # without), so it is registered only where the model's pose was not used.
                skip = self.method.estimate_many([(first, frame)], [None])[0]
        self._record(prev.index, f, consecutive, "odometry")
        if skip is not None:
            self._record(first.index, f, skip, "skip")
        if consecutive.success:
            pose = self.poses[-1] @ consecutive.result.T_a_b
            self.last_motion = (consecutive.result.T_a_b, f - prev.index)
        elif skip is not None and skip.success:
            # The skip edge is judged by the robust solver; a weak trusted bridge with the motion it implies
            # keeps the graph connected over trusted edges whatever the solver decides.
            pose = self.poses[-2] @ skip.result.T_a_b
            self._bridge(prev.index, f, invert_pose(self.poses[-1]) @ pose, consecutive.result.reason)
        elif self.last_motion is None or f - self.last_linked > self.config.lost_after_frames:
            # Without any measured motion in this segment a constant-velocity bridge would only say "did not move".
            why = (
                "the segment's first keyframe pair failed (no motion to bridge with)"
                if self.last_motion is None
                else f"no keyframe pair registered for {f - self.last_linked} frames "
                f"(> register.lost_after_frames={self.config.lost_after_frames})"
            )
            reason = f"{why}: {consecutive.result.reason}; segment {segment + 1} starts"
            self.failures.append({"kind": "tracking_lost", "frames": [prev.index, f], "reason": reason})
            logger.warning("keyframes %d-%d: tracking lost, %s", prev.index, f, reason)
            self._start_segment(f, frame, segment + 1)
            return
        else:
            pose = self.poses[-1] @ guess
            self._bridge(prev.index, f, guess, consecutive.result.reason)
        if consecutive.success or (skip is not None and skip.success):
            self.last_linked = f
        self._append(f, frame, segment, pose)

    def _track_model(self, prev: Frame, frame: Frame, estimate: EdgeEstimate) -> tuple[EdgeEstimate, bool]:
        """Track the frames after keyframe ``prev`` up to keyframe ``frame`` against the model.

        Each frame starts from the last one's model pose moved by an even share of the edge's motion; those
        accepted are fused and, while the model is mature (``model_min_frames``), recorded (``self.tracked``)
        relative to ``prev``. Returns ``estimate`` with the relative pose of the two keyframes' model poses where
        ``frame``'s tracking is accepted and passes the geometric check and the model was mature, else
        ``estimate`` unchanged; and whether the model's pose was used. When the edge failed or ``frame`` was
        not tracked, the model restarts from ``frame``, so that only poses consistent with it are ever fused.
        """
        tracker = self.tracker
        assert tracker is not None
        if not estimate.success:
            tracker.restart(frame)
            return estimate, False
        T_model_prev = T_model = tracker.pose
        step = scale_motion(estimate.result.T_a_b, 1.0 / (frame.index - prev.index))
        for g in range(prev.index + 1, frame.index):
            T_model = T_model @ step
            between = self.frames(g)
            if between is not None and valid_depth_pixels(between) >= self.config.min_depth_pixels:
                mature = tracker.mature
                tracked = tracker.track(between, T_model)
                if tracked is not None:
                    T_model = tracked
                    if mature:
                        self.tracked[g] = (prev.index, invert_pose(T_model_prev) @ T_model)
        mature = tracker.mature
        tracked = tracker.track(frame, T_model @ step)
        problem = "not tracked"
        if tracked is not None:
            T = invert_pose(T_model_prev) @ tracked
            overlap, problem = self.method.check(prev, frame, T)
        if problem:
            logger.debug("keyframe %d: frame-to-model pose not used (%s); the model restarts", frame.index, problem)
            tracker.restart(frame)
            return estimate, False
        tracker.pose = tracked
        if not mature:
            return estimate, False
        self.counts["model_tracked"] += 1
        result = replace(estimate.result, T_a_b=T)
        return replace(estimate, result=result, quality=overlap.overlap, residual=overlap.residual), True

    def _start_segment(self, f: int, frame: Frame, segment: int) -> None:
        self.last_motion, self.last_linked = None, f
        if self.tracker is not None:
            self.tracker.restart(frame)
        self._append(f, frame, segment, np.eye(4))

    def _append(self, f: int, frame: Frame, segment: int, pose: np.ndarray) -> None:
        self.keyframes.append(f)
        self.segments.append(segment)
        self.poses.append(pose)
        self.window = [*self.window[-1:], frame]

    def _constant_velocity(self, gap: int) -> np.ndarray:
        """The last good relative motion scaled to a gap of ``gap`` frames (identity when there is none)."""
        if self.last_motion is None:
            return np.eye(4)
        T, last_gap = self.last_motion
        return scale_motion(T, gap / max(last_gap, 1))

    def _record(self, i: int, j: int, estimate: EdgeEstimate, origin: str) -> None:
        if estimate.success:
            r = estimate.result
            self.counts[origin] += 1
            edge = RegisteredEdge(i, j, r.T_a_b, r.information, origin, estimate.refined, r.confidence)
            edge.quality, edge.residual = estimate.quality, estimate.residual
            self.edges.append(edge)
        else:
            self.counts[f"{origin}_failed"] += 1
            self.failures.append({"kind": f"{origin}_pair", "frames": [i, j], "reason": estimate.result.reason})
            logger.debug("%s pair %d-%d failed: %s", origin, i, j, estimate.result.reason)

    def _bridge(self, i: int, j: int, T: np.ndarray, reason: str) -> None:
        cfg = self.config
        sigma_r = np.radians(cfg.bridge_sigma_rotation_deg)
        info = np.diag([1 / sigma_r**2] * 3 + [1 / cfg.bridge_sigma_translation**2] * 3)
        self.edges.append(RegisteredEdge(i, j, T, info, "bridge"))
        self.counts["bridge"] += 1
        self.failures.append(
            {"kind": "bridged", "frames": [i, j], "reason": f"bridged with constant velocity: {reason}"}
        )
        logger.warning("keyframes %d-%d: bridged with constant velocity (%s)", i, j, reason)


_MODEL_MIN_COVERAGE = 0.5
"""Frame-to-model tracking needs the model's ray cast to cover this fraction of the frame's valid depth."""


class _ModelTracker:
    """Frame-to-model tracking (``register.track_model``): a TSDF (``recon.tsdf.TsdfVolume``) of the frames
    tracked since the model last (re)started, in the model's own world frame (that first frame's camera).

    ``pose`` is the last keyframe's pose in that frame. Frames are fused and ray cast at the odometry's
    resolution (``refine_width``) and tracked by ``refine_pose`` with ``model_method`` and the tighter
    ``model_depth_outlier``. Only accepted poses are fused, so a wrong pose never enters the model.
    """

    def __init__(self, config: RegisterConfig) -> None:
        self.config = config
        self.volume: TsdfVolume | None = None
        self.pose = np.eye(4)

    @property
    def mature(self) -> bool:
        """Whether the model holds ``model_min_frames`` frames, so that its poses are used."""
        return self.volume is not None and self.volume.frames_integrated >= self.config.model_min_frames

    def restart(self, frame: Frame) -> None:
        """A new model holding only ``frame``, at the identity."""
        cfg = self.config
        self.volume = TsdfVolume(cfg.model_voxel_size, cfg.model_trunc_voxel_multiplier, 0.0, cfg.refine_depth_max)
        self.pose = np.eye(4)
        color, depth, intr = self._view(frame)
        self.volume.integrate(color, depth, self.pose, intr)

    def track(self, frame: Frame, T_model_guess: np.ndarray) -> np.ndarray | None:
        """``frame``'s pose in the model frame, tracked against the model ray cast at ``T_model_guess``, and fused;
        None (nothing fused) when the cast covers too little of the frame or the odometry is not accepted
        (``refine_pose``'s fitness and ``refine_max_*`` bounds)."""
        assert self.volume is not None
        cfg = self.config
        color, depth, intr = self._view(frame)
        weight = min(cfg.model_weight_threshold, float(self.volume.frames_integrated))
        model_color, model_depth = self.volume.ray_cast(T_model_guess, intr, depth, weight)
        # The fitness counts the frame's pixels with a match; the model's view may cover less of the frame (parts
        # not yet fused), which lowers the fitness a correct pose reaches in proportion.
        coverage = min(1.0, np.count_nonzero(model_depth) / max(np.count_nonzero(depth), 1))
        if coverage < _MODEL_MIN_COVERAGE:
            logger.debug("frame %d: frame-to-model tracking not used: model coverage %.2f", frame.index, coverage)
            return None
        model_view = Frame(-1, frame.timestamp, model_color, model_depth, intr)
        view = Frame(frame.index, frame.timestamp, color, depth, intr)
        track_cfg = replace(
            cfg,
            refine_method=cfg.model_method,
            refine_min_fitness=cfg.refine_min_fitness * coverage,
            refine_depth_outlier=cfg.model_depth_outlier,
            refine_depth_huber=cfg.model_depth_outlier / 2,
        )
        ref = refine_pose(model_view, view, np.eye(4), track_cfg)
        if not ref.accepted:
            logger.debug("frame %d: frame-to-model tracking not used: %s", frame.index, ref.reason)
            return None
        T_model = T_model_guess @ ref.T_a_b
        self.volume.integrate(color, depth, T_model, intr)
        return T_model

    def _view(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
        """(colour, depth, intrinsics) of ``frame`` at the odometry's resolution (``_subsample``)."""
        cfg = self.config
        return _subsample(frame, min(1.0, cfg.refine_width / frame.depth.shape[1]), cfg.refine_depth_max)


def _track_between(
    frames: FrameGetter, builder: _GraphBuilder, config: RegisterConfig, skip: set[int]
) -> dict[int, tuple[int, np.ndarray]]:
    """``T_k_f`` by RGB-D odometry for the frames f between consecutive keyframes k, k' of a segment, except
    those in ``skip`` (already tracked against the model, which is the better estimate).

    Each odometry starts from the chained relative pose T_k_k' interpolated at f's position (so a fast
    motion still starts near the answer); frames whose refinement is rejected are left to interpolation.
    """
    out: dict[int, tuple[int, np.ndarray]] = {}
    ks, segs, poses = builder.keyframes, builder.segments, builder.poses
    for p in range(len(ks) - 1):
        if segs[p] != segs[p + 1] or ks[p + 1] - ks[p] < 2:
            continue
        key = frames(ks[p])
        if key is None:
            continue
        T_k_next = invert_pose(poses[p]) @ poses[p + 1]
        for f in range(ks[p] + 1, ks[p + 1]):
            if f in skip:
                continue
            frame = frames(f)
            if valid_depth_pixels(frame) < config.min_depth_pixels:
                continue
            assert frame is not None
            init = scale_motion(T_k_next, (f - ks[p]) / (ks[p + 1] - ks[p]))
            ref = refine_pose(key, frame, init, config)
            if ref.accepted:
                out[f] = (ks[p], ref.T_a_b)
    return out


def _frame_failures(status: np.ndarray, unreadable: dict[int, str]) -> list[dict[str, Any]]:
    """Report entries for runs of examined frames without usable depth, and for unreadable frames."""
    out: list[dict[str, Any]] = []
    bad = np.flatnonzero(status == 0)
    bad = np.array([b for b in bad if int(b) not in unreadable], dtype=np.int64)
    if len(bad):
        breaks = np.flatnonzero(np.diff(bad) > 1)
        for lo, hi in zip(np.r_[0, breaks + 1], np.r_[breaks, len(bad) - 1], strict=True):
            first, last = int(bad[lo]), int(bad[hi])
            out.append(
                {
                    "kind": "no_depth",
                    "frames": [first, last],
                    "count": last - first + 1,
                    "reason": "too few valid depth pixels to be a keyframe",
                }
            )
    for index, reason in sorted(unreadable.items()):
        out.append({"kind": "unreadable", "frames": [index, index], "reason": reason})
    return out
