"""Non-learned pairwise baselines: the paper's RANSAC + descriptor pipelines and Open3D RGB-D odometry.

Registered names (see ``recon.pairwise.base.METHODS``):

- ``identity``: ``T_a_b = I``, the floor every method must beat.
- ``sift``, ``orb``: 2D keypoints and descriptors (OpenCV) matched with Lowe's ratio test, lifted
  to 3D with the depth at each keypoint, then Open3D's correspondence RANSAC (as in the paper).
- ``sift-refit``: ``sift`` followed by a least-squares Kabsch refit on RANSAC's inliers (repeated a
  few times, re-selecting inliers with the refitted pose). RANSAC's pose is the fit of only 3 points.
- ``fpfh``: voxel-downsampled point clouds, FPFH features, Open3D's feature-matching RANSAC.
- ``odometry-p2p``, ``odometry-hybrid``: Open3D tensor multi-scale RGB-D odometry (point-to-plane,
  or depth + intensity), which assumes small motion from the identity initialisation.

Every method returns ``T_a_b`` (points of camera b into camera a), fails with a reason (never raises
or returns NaN) on unusable input, and measures its own ``seconds``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import partial

import cv2
import numpy as np
import open3d as o3d

from recon.geometry import backproject, transform_points
from recon.pairwise.base import PairwiseMethodBase, correspondence_information, register_method
from recon.types import Frame, PairResult

log = logging.getLogger(__name__)

__all__ = [
    "FpfhRansac",
    "Identity",
    "KeypointRansac",
    "RgbdOdometry",
    "kabsch",
]

_reg = o3d.pipelines.registration


# --------------------------------------------------------------------------------------------- helpers


def kabsch(points_a: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Least-squares rigid ``T_a_b`` (4, 4) minimising ``sum |p_a - T_a_b p_b|^2``; reflection-safe.

    points_a, points_b: (N, 3) corresponding points in cameras a and b, N >= 3, metres.
    """
    pa = np.asarray(points_a, dtype=np.float64)
    pb = np.asarray(points_b, dtype=np.float64)
    ca, cb = pa.mean(axis=0), pb.mean(axis=0)
    H = (pb - cb).T @ (pa - ca)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = ca - R @ cb
    return T


def _residuals(points_a: np.ndarray, points_b: np.ndarray, T_a_b: np.ndarray) -> np.ndarray:
    """(N,) distances ``|p_a - T_a_b p_b|`` in metres."""
    return np.linalg.norm(points_a - transform_points(T_a_b, points_b), axis=1)


def _valid_depth_count(frame: Frame, depth_max: float) -> int:
    depth = frame.depth
    return int(np.count_nonzero((depth > 0) & (depth < depth_max) & np.isfinite(depth)))


def _check_depth(frame_a: Frame, frame_b: Frame, min_pixels: int, depth_max: float) -> str:
    """A failure reason when either frame has fewer than ``min_pixels`` valid depth pixels, else ''."""
    for label, frame in (("a", frame_a), ("b", frame_b)):
        count = _valid_depth_count(frame, depth_max)
        if count < min_pixels:
            return f"frame {label} has {count} valid depth pixels (< {min_pixels})"
    return ""


def _result_from_inliers(
    T_a_b: np.ndarray,
    points_a: np.ndarray,
    points_b: np.ndarray,
    n_candidates: int,
    saturation: int,
) -> PairResult:
    """A successful result with the inliers as correspondences.

    Confidence: inlier ratio among the ``n_candidates`` correspondences, scaled down linearly when
    there are fewer than ``saturation`` inliers (a perfect fit of 6 points proves little).
    """
    info, _ = correspondence_information(points_a, points_b, T_a_b)
    n = len(points_a)
    confidence = (n / max(n_candidates, 1)) * min(1.0, n / saturation)
    return PairResult(
        T_a_b=T_a_b,
        success=True,
        confidence=float(np.clip(confidence, 0.0, 1.0)),
        information=info,
        points_a=points_a,
        points_b=points_b,
        weights=np.ones(n),
    )


def _point_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def _seed_open3d(seed: int | None) -> None:
    if seed is not None:
        o3d.utility.random.seed(int(seed))


# ---------------------------------------------------------------------------------------------- identity


@dataclass
class Identity(PairwiseMethodBase):
    """``T_a_b = I`` with zero confidence and zero information: the floor for every benchmark."""

    name: str = "identity"

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        return PairResult(T_a_b=np.eye(4), success=True, confidence=0.0)


# ------------------------------------------------------------------------------------ keypoints + RANSAC


@dataclass
class _RansacSettings(PairwiseMethodBase):
    """What the RANSAC baselines share: Open3D's RANSAC iterations / confidence and edge-length check, the
    inliers a pose needs, the depth a frame needs (pixels within ``depth_max`` metres), the inlier count at which
    the confidence saturates, and the seed (None: Open3D's random one)."""

    max_iterations: int = 100_000
    ransac_confidence: float = 0.999
    edge_length_ratio: float = 0.9
    min_inliers: int = 8
    min_depth_pixels: int = 1000
    depth_max: float = 10.0
    confidence_saturation: int = 50
    seed: int | None = 0


@dataclass
class KeypointRansac(_RansacSettings):
    """2D keypoints matched by descriptor, lifted to 3D by depth, then Open3D correspondence RANSAC.

    detector: ``"sift"`` (L2 descriptors) or ``"orb"`` (binary, Hamming). ratio: Lowe's ratio test
    threshold on the two nearest neighbours (b -> a). max_distance: RANSAC inlier distance, metres.
    refit_iterations: 0 keeps RANSAC's pose; n > 0 refits by least squares (Kabsch) on the inliers
    n times, re-selecting inliers at ``max_distance`` with each refitted pose.
    """

    name: str = "sift"
    detector: str = "sift"
    ratio: float = 0.8
    max_features: int = 0
    max_distance: float = 0.05
    refit_iterations: int = 0
    min_matches: int = 10

    def __post_init__(self) -> None:
        if self.detector == "sift":
            self._detector = cv2.SIFT_create(nfeatures=self.max_features)
            self._norm = cv2.NORM_L2
        elif self.detector == "orb":
            self._detector = cv2.ORB_create(nfeatures=self.max_features or 3000)
            self._norm = cv2.NORM_HAMMING
        else:
            raise ValueError(f"unknown detector {self.detector!r} (sift, orb)")
        self._matcher = cv2.BFMatcher(self._norm)

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        reason = _check_depth(frame_a, frame_b, self.min_depth_pixels, self.depth_max)
        if reason:
            return PairResult.failed(reason)
        pts_a, desc_a = self._features(frame_a)
        pts_b, desc_b = self._features(frame_b)
        if len(pts_a) < self.min_matches or len(pts_b) < self.min_matches:
            return PairResult.failed(f"too few keypoints with depth ({len(pts_a)}, {len(pts_b)})")
        matches = self._match(desc_a, desc_b)
        if len(matches) < self.min_matches:
            return PairResult.failed(f"{len(matches)} matches after the ratio test (< {self.min_matches})")
        corr_a, corr_b = pts_a[matches[:, 0]], pts_b[matches[:, 1]]
        T = self._ransac(corr_a, corr_b)
        if T is None:
            return PairResult.failed("RANSAC found no pose")
        inliers = _residuals(corr_a, corr_b, T) < self.max_distance
        for _ in range(self.refit_iterations):
            if inliers.sum() < 3:
                break
            T = kabsch(corr_a[inliers], corr_b[inliers])
            inliers = _residuals(corr_a, corr_b, T) < self.max_distance
        if inliers.sum() < self.min_inliers:
            return PairResult.failed(f"{int(inliers.sum())} RANSAC inliers (< {self.min_inliers})")
        return _result_from_inliers(T, corr_a[inliers], corr_b[inliers], len(matches), self.confidence_saturation)

    def _features(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints with valid depth: points (N, 3) in the frame's camera, metres, and descriptors (N, D)."""
        grey = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
        keypoints, descriptors = self._detector.detectAndCompute(grey, None)
        if descriptors is None or not keypoints:
            return np.zeros((0, 3)), np.zeros((0, 1), dtype=np.float32)
        uv = np.array([kp.pt for kp in keypoints], dtype=np.float64)
        h, w = frame.depth.shape
        cols = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
        rows = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
        z = frame.depth[rows, cols].astype(np.float64)
        valid = (z > 0) & (z < self.depth_max) & np.isfinite(z)
        K = frame.intrinsics
        uv, z = uv[valid], z[valid]
        points = np.stack([(uv[:, 0] - K.cx) * z / K.fx, (uv[:, 1] - K.cy) * z / K.fy, z], axis=1)
        return points, descriptors[valid]

    def _match(self, desc_a: np.ndarray, desc_b: np.ndarray) -> np.ndarray:
        """(M, 2) index pairs (into a, into b): b's descriptors whose nearest neighbour in a passes the ratio test."""
        knn = self._matcher.knnMatch(desc_b, desc_a, k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        pairs = [(m.trainIdx, m.queryIdx) for m in good]
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)

    def _ransac(self, corr_a: np.ndarray, corr_b: np.ndarray) -> np.ndarray | None:
        """RANSAC ``T_a_b`` from (M, 3) matched points, or None when it finds no consensus."""
        _seed_open3d(self.seed)
        index = np.repeat(np.arange(len(corr_a), dtype=np.int32)[:, None], 2, axis=1)
        result = _reg.registration_ransac_based_on_correspondence(
            _point_cloud(corr_b),  # source: camera b
            _point_cloud(corr_a),  # target: camera a, so the result maps b into a
            o3d.utility.Vector2iVector(index),
            self.max_distance,
            _reg.TransformationEstimationPointToPoint(False),
            3,
            [
                _reg.CorrespondenceCheckerBasedOnEdgeLength(self.edge_length_ratio),
                _reg.CorrespondenceCheckerBasedOnDistance(self.max_distance),
            ],
            _reg.RANSACConvergenceCriteria(self.max_iterations, self.ransac_confidence),
        )
        T = np.asarray(result.transformation, dtype=np.float64)
        if len(result.correspondence_set) == 0 or not np.all(np.isfinite(T)):
            return None
        return T


# --------------------------------------------------------------------------------------- FPFH + RANSAC


@dataclass
class FpfhRansac(_RansacSettings):
    """Geometry only: voxel-downsampled clouds, normals, FPFH, Open3D's feature-matching RANSAC.

    voxel: downsampling size, metres; normals use radius 2 x voxel, FPFH 5 x voxel, and RANSAC's
    inlier distance is ``distance_factor`` x voxel. ``depth_stride`` subsamples pixels before the voxel
    grid (speed only; the grid is much coarser than the pixels).
    """

    name: str = "fpfh"
    voxel: float = 0.05
    distance_factor: float = 1.5
    mutual_filter: bool = True
    depth_stride: int = 2
    min_points: int = 50

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        reason = _check_depth(frame_a, frame_b, self.min_depth_pixels, self.depth_max)
        if reason:
            return PairResult.failed(reason)
        cloud_a, cloud_b = self._cloud(frame_a), self._cloud(frame_b)
        n_a, n_b = len(cloud_a.points), len(cloud_b.points)
        if min(n_a, n_b) < self.min_points:
            return PairResult.failed(f"too few points after {self.voxel} m voxels ({n_a}, {n_b})")
        feat_a, feat_b = self._fpfh(cloud_a), self._fpfh(cloud_b)
        distance = self.distance_factor * self.voxel
        _seed_open3d(self.seed)
        result = _reg.registration_ransac_based_on_feature_matching(
            cloud_b,  # source: camera b
            cloud_a,  # target: camera a, so the result maps b into a
            feat_b,
            feat_a,
            self.mutual_filter,
            distance,
            _reg.TransformationEstimationPointToPoint(False),
            3,
            [
                _reg.CorrespondenceCheckerBasedOnEdgeLength(self.edge_length_ratio),
                _reg.CorrespondenceCheckerBasedOnDistance(distance),
            ],
            _reg.RANSACConvergenceCriteria(self.max_iterations, self.ransac_confidence),
        )
        T = np.asarray(result.transformation, dtype=np.float64)
        corres = np.asarray(result.correspondence_set, dtype=np.int64).reshape(-1, 2)  # (source b, target a)
        if len(corres) < self.min_inliers or not np.all(np.isfinite(T)):
            return PairResult.failed(f"RANSAC found {len(corres)} inliers (< {self.min_inliers})")
        points_a = np.asarray(cloud_a.points)[corres[:, 1]]
        points_b = np.asarray(cloud_b.points)[corres[:, 0]]
        return _result_from_inliers(T, points_a, points_b, min(n_a, n_b), self.confidence_saturation)

    def _cloud(self, frame: Frame) -> o3d.geometry.PointCloud:
        """Voxel-downsampled cloud in the frame's camera, metres."""
        depth = np.where(np.isfinite(frame.depth) & (frame.depth < self.depth_max), frame.depth, 0)
        points, _ = backproject(depth, frame.intrinsics, self.depth_stride)
        return _point_cloud(points).voxel_down_sample(self.voxel)

    def _fpfh(self, cloud: o3d.geometry.PointCloud) -> o3d.pipelines.registration.Feature:
        """FPFH features (33, N) of a non-empty cloud; estimates its normals (oriented to the camera) first."""
        search = o3d.geometry.KDTreeSearchParamHybrid
        cloud.estimate_normals(search(radius=2 * self.voxel, max_nn=30))
        cloud.orient_normals_towards_camera_location(np.zeros(3))
        return _reg.compute_fpfh_feature(cloud, search(radius=5 * self.voxel, max_nn=100))


# --------------------------------------------------------------------------------------- RGB-D odometry


@dataclass
class RgbdOdometry(PairwiseMethodBase):
    """Open3D tensor multi-scale RGB-D odometry from the identity (small motion only).

    method: ``"point-to-plane"`` or ``"hybrid"`` (depth + intensity). Frame b is Open3D's source and a
    its target, so Open3D's source-to-target transformation is ``T_a_b``. The result fails when
    the inlier fraction (Open3D's fitness, the fraction of *all* pixels with an inlier correspondence,
    divided by the fraction of b's pixels with valid depth) is below ``min_fitness``; this inlier
    fraction is also the confidence. iterations: Gauss-Newton iterations per pyramid level, coarsest
    first (Open3D's order).
    information: Open3D's ``compute_odometry_information_matrix`` (dense point-to-point J^T J over
    the pixels within ``info_distance`` metres, ordered (rotation, translation), left perturbation; unit
    sigma, as Open3D's reconstruction system uses it).
    """

    name: str = "odometry-hybrid"
    method: str = "hybrid"
    depth_max: float = 4.0
    min_fitness: float = 0.7
    """Measured on pairs 20 frames apart: converged point-to-plane runs had inlier fractions 0.80-0.93 on
    SUN3D fragment-2 and mostly above 0.7 on 7-Scenes; diverged runs 0.3-0.45 on SUN3D, up to 0.73 on 7-Scenes."""
    iterations: tuple[int, ...] = (20, 10, 5)
    info_distance: float = 0.07
    min_depth_pixels: int = 1000

    def __post_init__(self) -> None:
        methods = {
            "point-to-plane": o3d.t.pipelines.odometry.Method.PointToPlane,
            "hybrid": o3d.t.pipelines.odometry.Method.Hybrid,
        }
        if self.method not in methods:
            raise ValueError(f"unknown odometry method {self.method!r} ({', '.join(methods)})")
        self._method = methods[self.method]

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        reason = _check_depth(frame_a, frame_b, self.min_depth_pixels, self.depth_max)
        if reason:
            return PairResult.failed(reason)
        K = o3d.core.Tensor(frame_a.intrinsics.K, o3d.core.float64)
        source, target = self._rgbd(frame_b), self._rgbd(frame_a)
        criteria = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(n) for n in self.iterations]
        try:
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                source, target, K, o3d.core.Tensor(np.eye(4)), 1.0, self.depth_max, criteria, self._method
            )
        except RuntimeError as exc:  # Open3D raises on degenerate systems
            return PairResult.failed(f"odometry failed: {exc}")
        T = result.transformation.numpy().astype(np.float64)
        if not np.all(np.isfinite(T)):
            return PairResult.failed("odometry returned a non-finite pose")
        valid_b = _valid_depth_count(frame_b, self.depth_max) / frame_b.depth.size
        fitness = float(result.fitness) / valid_b
        if fitness < self.min_fitness:
            return PairResult.failed(f"odometry inlier fraction {fitness:.3f} < {self.min_fitness}")
        info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
            source.depth, target.depth, K, o3d.core.Tensor(T), self.info_distance, 1.0, self.depth_max
        ).numpy()
        return PairResult(T_a_b=T, success=True, confidence=float(np.clip(fitness, 0.0, 1.0)), information=info)

    @staticmethod
    def _rgbd(frame: Frame) -> o3d.t.geometry.RGBDImage:
        color = o3d.t.geometry.Image(np.ascontiguousarray(frame.color))
        depth = o3d.t.geometry.Image(np.ascontiguousarray(frame.depth, dtype=np.float32))
        return o3d.t.geometry.RGBDImage(color, depth)


# Factories are partials so that make_method can check option names against the signature.
register_method("identity", Identity)
register_method("sift", partial(KeypointRansac, name="sift", detector="sift"))
register_method("sift-refit", partial(KeypointRansac, name="sift-refit", detector="sift", refit_iterations=3))
register_method("orb", partial(KeypointRansac, name="orb", detector="orb"))
register_method("fpfh", partial(FpfhRansac, name="fpfh"))
register_method("odometry-p2p", partial(RgbdOdometry, name="odometry-p2p", method="point-to-plane"))
# Hybrid converges more slowly than point-to-plane: on SUN3D pairs 10 frames apart it stopped short
# of the pose with (20, 10, 5) iterations per scale (11.6 cm off) and reached it with (40, 20, 10) (1.7 cm).
register_method(
    "odometry-hybrid", partial(RgbdOdometry, name="odometry-hybrid", method="hybrid", iterations=(40, 20, 10))
)
