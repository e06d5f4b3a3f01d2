"""Open3D refinement of a relative pose: tensor RGB-D odometry and multi-scale ICP (``register.refine``).

``refine_pose`` runs the stages of a refinement method (``point-to-plane``, ``hybrid``, ``icp``, ``colored-icp``,
joined by ``+``) from an initial ``T_a_b`` and accepts the result when its inlier fraction is high enough and it
moved the pose within bounds; ``surface_fitness`` measures a pose by the share of the scene's surface that agrees
under it (by area, where the odometry and the geometric check count pixels). ICP's downsampled clouds are cached by
a ``CloudCache`` the caller holds (a keyframe takes part in several edges), never by a module global. Poses follow
``recon.types``.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import open3d as o3d

from recon.config import RefineConfig, refine_stages
from recon.geometry import backproject, invert_pose, nearest_indices, rotation_angle_deg, sampled_intrinsics
from recon.types import Frame

__all__ = [
    "CloudCache",
    "Refinement",
    "pair_depth_max",
    "refine_pose",
    "runs_odometry",
    "subsample_frame",
    "surface_fitness",
]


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
"""Refinement stages by Open3D tensor multi-scale RGB-D odometry (image pyramids of ``width``)."""

_ICP_METHODS = ("icp", "colored-icp")
"""Refinement stages by Open3D tensor multi-scale ICP on voxel-downsampled clouds (``icp.voxels``):
point-to-plane, or coloured ICP (Park et al. 2017, Open3D's reconstruction system's refinement)."""


def subsample_frame(frame: Frame, scale: float, depth_max: float) -> tuple[np.ndarray, np.ndarray, Any]:
    """(colour (h, w, 3) uint8, depth (h, w) float32 metres with 0 invalid, Intrinsics) of a frame at ``scale``.

    Depth is subsampled at the nearest pixel (averaging would invent depths at edges), colour area-averaged;
    the intrinsics are those of the depth pixels taken (``sampled_intrinsics``; pixel centres at integer
    coordinates).
    """
    color, depth, intr = frame.color, np.asarray(frame.depth, dtype=np.float32), frame.intrinsics
    h0, w0 = depth.shape
    if scale != 1.0:
        w, h = max(int(round(w0 * scale)), 8), max(int(round(h0 * scale)), 8)
        rows, cols = nearest_indices(h0, h), nearest_indices(w0, w)
        depth = depth[np.ix_(rows, cols)]
        color = cv2.resize(color, (w, h), interpolation=cv2.INTER_AREA)
        intr = sampled_intrinsics(intr, rows, cols)
    depth = np.where(np.isfinite(depth) & (depth > 0) & (depth <= depth_max), depth, np.float32(0.0))
    return color, depth, intr


def _odometry_image(frame: Frame, scale: float, depth_max: float) -> tuple[o3d.t.geometry.RGBDImage, np.ndarray, float]:
    """(Open3D RGBD image, K (3, 3), fraction of valid depth pixels) of a frame at ``scale`` (``_subsample``)."""
    color, depth, intr = subsample_frame(frame, scale, depth_max)
    valid = float(np.count_nonzero(depth)) / depth.size
    image = o3d.t.geometry.RGBDImage(
        o3d.t.geometry.Image(np.ascontiguousarray(color)),
        o3d.t.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)),
    )
    return image, intr.K, valid


class CloudCache:
    """Voxel-downsampled point clouds (normals, colours; colour gradients for coloured ICP) of recent frames.

    A keyframe takes part in several edges (odometry, skip, loops), so its clouds are built once. Keyed by the
    frame's index and checked by identity, so a different ``Frame`` with the same index is rebuilt.
    """

    def __init__(self, capacity: int = 8) -> None:
        self.capacity = capacity
        self._entries: OrderedDict[int, tuple[Frame, dict[tuple[float, ...], o3d.t.geometry.PointCloud]]] = (
            OrderedDict()
        )

    def get(self, frame: Frame, config: RefineConfig, voxel: float, colored: bool) -> o3d.t.geometry.PointCloud:
        """The cloud of ``frame`` (camera coordinates, metres) at voxel size ``voxel`` metres."""
        entry = self._entries.get(frame.index)
        if entry is None or entry[0] is not frame:
            entry = (frame, {})
            self._entries[frame.index] = entry
        self._entries.move_to_end(frame.index)
        while len(self._entries) > self.capacity:
            self._entries.popitem(last=False)
        key = (float(voxel), float(config.icp.width), float(config.depth_max), float(colored))
        if key not in entry[1]:
            entry[1][key] = _make_cloud(frame, config, voxel, colored)
        return entry[1][key]


def _make_cloud(frame: Frame, config: RefineConfig, voxel: float, colored: bool) -> o3d.t.geometry.PointCloud:
    """Frame's depth at ``icp.width`` back-projected, voxel-downsampled, with normals (oriented towards the
    camera), colours in [0, 1] and, when ``colored``, colour gradients (for coloured ICP)."""
    scale = min(1.0, config.icp.width / frame.depth.shape[1])
    color, depth, intr = subsample_frame(frame, scale, config.depth_max)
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


def pair_depth_max(frame_a: Frame, frame_b: Frame, config: RefineConfig) -> float:
    """The odometry's depth limit for a pair, metres: ``depth_max``, raised to the
    ``depth_keep`` quantile of either frame's valid depth where that lies beyond it (a scene mostly
    farther than the limit), at most to ``depth_max_far``."""
    limit = config.depth_max
    if config.depth_keep > 0:
        for frame in (frame_a, frame_b):
            depth = np.asarray(frame.depth)[::8, ::8]
            valid = depth[np.isfinite(depth) & (depth > 0)]
            if len(valid):
                limit = max(limit, float(np.quantile(valid, config.depth_keep)))
    return min(limit, max(config.depth_max, config.depth_max_far))


def _odometry_stage(
    frame_a: Frame, frame_b: Frame, init: np.ndarray, method: str, config: RefineConfig
) -> tuple[np.ndarray, float, str]:
    """(T_a_b, inlier fraction of b's valid depth pixels, error message or '') of tensor RGB-D odometry."""
    scale = min(1.0, config.width / frame_b.depth.shape[1])
    depth_max = pair_depth_max(frame_a, frame_b, config)
    source, K, valid_b = _odometry_image(frame_b, scale, depth_max)
    target, _, _ = _odometry_image(frame_a, scale, depth_max)
    if valid_b <= 0:
        return init, 0.0, "frame b has no valid depth"
    criteria = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(int(n)) for n in config.iterations]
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
            o3d.t.pipelines.odometry.OdometryLossParams(config.depth_outlier, config.depth_huber),
        )
    except RuntimeError as exc:  # Open3D raises on degenerate systems (too few correspondences)
        return init, 0.0, f"odometry failed: {exc}"
    T = result.transformation.numpy().astype(np.float64)
    return T, float(result.fitness) / valid_b, ""


def _icp_stage(
    frame_a: Frame, frame_b: Frame, init: np.ndarray, method: str, config: RefineConfig, clouds: CloudCache
) -> tuple[np.ndarray, float, str]:
    """(T_a_b, fitness at the finest scale, error message or '') of multi-scale point-to-plane / coloured ICP.

    Frame b's cloud is the source, a's the target; at each voxel size v of ``icp.voxels`` (coarse to
    fine) correspondences lie within ``icp.distance`` * v metres. Fitness: the fraction of b's
    downsampled points with a correspondence at the finest scale.
    """
    reg = o3d.t.pipelines.registration
    if method == "colored-icp":
        estimation = reg.TransformationEstimationForColoredICP(float(config.icp.lambda_geometric))
    else:
        estimation = reg.TransformationEstimationPointToPlane()
    T = np.asarray(init, dtype=np.float64)
    fitness = 0.0
    iterations = list(config.icp.iterations)
    for level, voxel in enumerate(config.icp.voxels):
        colored = method == "colored-icp"
        source, target = clouds.get(frame_b, config, voxel, colored), clouds.get(frame_a, config, voxel, colored)
        if len(source.point.positions) < 10 or len(target.point.positions) < 10:
            return init, 0.0, f"too few points at voxel {voxel} m"
        n_iter = int(iterations[min(level, len(iterations) - 1)])
        criteria = reg.ICPConvergenceCriteria(1e-6, 1e-6, n_iter)
        try:
            result = reg.icp(
                source,
                target,
                float(config.icp.distance * voxel),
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
    config: RefineConfig,
    bounds: tuple[float, float] | None = None,
    clouds: CloudCache | None = None,
) -> Refinement:
    """Refine ``T_a_b`` (points of b into a) from ``init_T_a_b`` with the stages of ``config.method``.

    Each stage (``refine_stages``) starts from the previous one's pose: Open3D tensor multi-scale RGB-D
    odometry (``hybrid``, ``point-to-plane``) or multi-scale ICP (``icp``, ``colored-icp``). Frame b is Open3D's
    source and a its target, so Open3D's source-to-target transformation is ``T_a_b``. Accepted when the last
    stage's inlier fraction reaches ``config.min_fitness`` and the pose moved by at most
    ``bounds`` = (metres, degrees) from the initial one (default ``max_translation``,
    ``max_rotation_deg``).
    """
    start = time.perf_counter()
    init = np.asarray(init_T_a_b, dtype=np.float64)
    max_m, max_deg = bounds if bounds is not None else (config.max_translation, config.max_rotation_deg)
    T, fitness = init, 0.0
    for stage in refine_stages(config.method):
        if stage in _ODOMETRY_METHODS:
            T, fitness, error = _odometry_stage(frame_a, frame_b, T, stage, config)
        else:
            clouds = clouds if clouds is not None else CloudCache()
            T, fitness, error = _icp_stage(frame_a, frame_b, T, stage, config, clouds)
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
    if fitness < config.min_fitness:
        problems.append(f"inlier fraction {fitness:.3f} < {config.min_fitness}")
    if moved_m > max_m:
        problems.append(f"moved {moved_m:.3f} m > {max_m}")
    if moved_deg > max_deg:
        problems.append(f"moved {moved_deg:.2f} deg > {max_deg}")
    if problems:
        return Refinement(
            init, False, fitness, moved_m, moved_deg, "refinement rejected: " + "; ".join(problems), seconds
        )
    return Refinement(T, True, fitness, moved_m, moved_deg, "", seconds)


def runs_odometry(method: str) -> bool:
    """Whether a refinement method (``refine_stages``) has an RGB-D odometry stage (pixel-weighted)."""
    return any(stage in _ODOMETRY_METHODS for stage in refine_stages(method))


def surface_fitness(
    frame_a: Frame, frame_b: Frame, T_a_b: np.ndarray, config: RefineConfig, clouds: CloudCache
) -> float:
    """The share of frame b's surface that agrees with a's under ``T_a_b``: of b's cloud at the finest
    ``icp.voxels`` size (one point per occupied voxel, so the share is by area, not by pixel), the points within
    ICP's correspondence distance (``icp.distance`` voxels) of a's cloud; the ICP stage's own fitness."""
    voxel = float(config.icp.voxels[-1])
    source, target = clouds.get(frame_b, config, voxel, False), clouds.get(frame_a, config, voxel, False)
    if len(source.point.positions) == 0 or len(target.point.positions) == 0:
        return 0.0
    reg = o3d.t.pipelines.registration
    result = reg.evaluate_registration(source, target, float(config.icp.distance * voxel), o3d.core.Tensor(T_a_b))
    return float(result.fitness)
