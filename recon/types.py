"""Shared vocabulary: intrinsics, frames, sequences, trajectories, meshes.

Conventions used everywhere in recon:

- Poses are 4x4 float64 ``T_world_cam`` (camera-to-world) in metres, OpenCV camera axes
  (x right, y down, z forward). A relative pose ``T_a_b`` maps points from camera b into camera a,
  so ``T_world_b = T_world_a @ T_a_b``.
- Depth is float32 metres with 0 for invalid, converted once by the reader. Colour is uint8 RGB.
- Timestamps are float64 seconds.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``.

    ``distortion`` holds OpenCV coefficients (k1, k2, p1, p2, k3) when the images are not undistorted.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] | None = None

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera with its image resized to ``width`` x ``height``.

        Uses the pixel-centre convention: a pixel centre at ``u`` maps to ``(u + 0.5) * s - 0.5``.
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
            distortion=self.distortion,
        )

    def as_dict(self) -> dict[str, float | int | list[float] | None]:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
            "distortion": list(self.distortion) if self.distortion else None,
        }


@dataclass
class Frame:
    """One RGB-D frame.

    color: (H, W, 3) uint8 RGB. depth: (H, W) float32 metres, 0 = invalid.
    T_world_cam: (4, 4) float64 ground-truth camera-to-world pose, or None.
    """

    index: int
    timestamp: float
    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    T_world_cam: np.ndarray | None = None


@dataclass
class Trajectory:
    """Timestamped camera poses.

    timestamps: (N,) float64 seconds. poses: (N, 4, 4) float64 ``T_world_cam``, camera-to-world, metres.
    """

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise ValueError(f"{len(self.timestamps)} timestamps for {len(self.poses)} poses")

    def __len__(self) -> int:
        return len(self.timestamps)

    def subset(self, indices: np.ndarray | list[int]) -> Trajectory:
        idx = np.asarray(indices, dtype=np.int64)
        return Trajectory(self.timestamps[idx], self.poses[idx])

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) camera centres in the world frame, metres."""
        return self.poses[:, :3, 3]


ImageLoader = Callable[[int], tuple[np.ndarray, np.ndarray]]
"""Loads (color (H, W, 3) uint8 RGB, depth (H, W) float32 metres) of the i-th frame of a sequence."""


@dataclass
class Sequence:
    """A random-access RGB-D sequence with lazy image decoding.

    ``load(i)`` decodes frame i's images only when asked. ``ground_truth`` holds one pose per frame
    (camera-to-world) where the recording has them; frames without a pose are not in the sequence's
    ground truth, so ``ground_truth_index`` says which frame each ground-truth pose belongs to.
    """

    name: str
    format: str
    intrinsics: Intrinsics
    timestamps: np.ndarray
    load: ImageLoader = field(repr=False)
    ground_truth: Trajectory | None = None
    ground_truth_index: np.ndarray | None = None
    source: str = ""
    frame_ids: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64)
        if self.frame_ids is None:
            self.frame_ids = np.arange(len(self.timestamps))
        if self.ground_truth is not None and self.ground_truth_index is None:
            self.ground_truth_index = np.arange(len(self.ground_truth))

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        i = i % n
        color, depth = self.load(i)
        return Frame(
            index=i,
            timestamp=float(self.timestamps[i]),
            color=color,
            depth=depth,
            intrinsics=self.intrinsics,
            T_world_cam=self.gt_pose(i),
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    @property
    def has_ground_truth(self) -> bool:
        return self.ground_truth is not None and len(self.ground_truth) > 0

    def gt_pose(self, i: int) -> np.ndarray | None:
        """(4, 4) ground-truth camera-to-world pose of frame i, or None where it has none."""
        if self.ground_truth is None or self.ground_truth_index is None:
            return None
        hits = np.flatnonzero(self.ground_truth_index == i)
        return self.ground_truth.poses[hits[0]].copy() if len(hits) else None

    def select(self, indices: list[int] | np.ndarray | range) -> Sequence:
        """A view of the given frames, renumbered from 0 (images still decoded lazily)."""
        idx = np.asarray(list(indices), dtype=np.int64)
        parent_load = self.load
        gt, gt_index = None, None
        if self.ground_truth is not None and self.ground_truth_index is not None:
            position = {int(f): k for k, f in enumerate(self.ground_truth_index)}
            keep = [(new, position[int(old)]) for new, old in enumerate(idx) if int(old) in position]
            gt = self.ground_truth.subset([k for _, k in keep])
            gt_index = np.array([new for new, _ in keep], dtype=np.int64)
        return replace(
            self,
            timestamps=self.timestamps[idx],
            load=lambda i: parent_load(int(idx[i])),
            ground_truth=gt,
            ground_truth_index=gt_index,
            frame_ids=np.asarray(self.frame_ids)[idx],
        )


class Mesh(NamedTuple):
    """A triangle mesh as arrays; unpacks as ``vertices, triangles, colors = mesh``.

    vertices: (V, 3) float64, metres (world frame for a fused mesh). triangles: (F, 3) int64 indices
    into vertices. colors: (V, 3) float64 RGB in [0, 1], or None when the mesh has no vertex colours.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray | None

    @staticmethod
    def empty() -> Mesh:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3)))

    @property
    def is_empty(self) -> bool:
        return len(self.triangles) == 0

    def canonical(self) -> Mesh:
        """The same mesh with vertices sorted by (x, y, z) and triangles by their vertex indices.

        Open3D's parallel marching cubes emits vertices in a different order on every run; sorting makes equal
        geometry give byte-equal files (so reruns can be compared, and cached results diffed).
        """
        order = np.lexsort(self.vertices.T[::-1])
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
        triangles = rank[self.triangles]
        # Rotate each triangle so its smallest index comes first (orientation kept), then sort the rows.
        first = np.argmin(triangles, axis=1)
        triangles = np.take_along_axis(triangles, (first[:, None] + np.arange(3)[None]) % 3, axis=1)
        triangles = triangles[np.lexsort(triangles.T[::-1])]
        return Mesh(self.vertices[order], triangles, self.colors[order])


@dataclass
class PairResult:
    """The outcome of registering frame b to frame a.

    T_a_b: (4, 4) float64, maps points from camera b into camera a (identity when ``success`` is False,
    never NaN). confidence: in [0, 1], higher is better. information: (6, 6) float64 information matrix
    of the pose, ordered (rotation, translation) as Open3D and GTSAM's Pose3 do, for a perturbation on
    the left of ``T_a_b``. points_a, points_b: (K, 3) corresponding points in their own camera frames,
    metres, with weights (K,); empty arrays when a method has no explicit correspondences.
    """

    T_a_b: np.ndarray
    success: bool
    reason: str = ""
    confidence: float = 0.0
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))
    points_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    points_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seconds: float = 0.0

    @staticmethod
    def failed(reason: str, seconds: float = 0.0) -> PairResult:
        """A failed registration: identity pose, zero confidence, ``reason`` for the report."""
        return PairResult(T_a_b=np.eye(4), success=False, reason=reason, seconds=seconds)


EDGE_KINDS = ("odometry", "skip", "bridge", "loop")
"""``odometry``: consecutive keyframes k-1, k; ``skip``: keyframes k-2, k; ``bridge``: a constant-velocity stand-in
for a failed consecutive pair; ``loop``: a loop closure. Odometry and bridge edges are trusted by the pose graph,
skip and loop edges judged by its robust solver."""


@dataclass
class Edge:
    """A relative-pose measurement between frames (or pose-graph nodes) i and j, the one edge type of recon.

    T_i_j: (4, 4) float64, maps points of camera j into camera i (``T_world_j = T_world_i @ T_i_j``), metres.
    information: (6, 6) float64, ordered (rotation, translation), for a perturbation on the left of ``T_i_j``.
    kind: one of ``EDGE_KINDS``. How it was measured (unmeasured for bridges and edges read from a file):
    refined (the Open3D refinement was accepted), confidence in [0, 1], overlap (fraction of j's depth agreeing
    with i's under ``T_i_j``, in [0, 1]), residual (median depth disagreement, metres) and method (whose pose it
    is: a pairwise method's name or ``motion guess``; '' where unmeasured).
    """

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray = field(default_factory=lambda: np.eye(6))
    kind: str = "odometry"
    refined: bool = False
    confidence: float = 0.0
    overlap: float = 0.0
    residual: float = float("nan")
    method: str = ""

    def __post_init__(self) -> None:
        self.i, self.j = int(self.i), int(self.j)
        self.T_i_j = np.asarray(self.T_i_j, dtype=np.float64).reshape(4, 4)
        self.information = np.asarray(self.information, dtype=np.float64).reshape(6, 6)
        if self.kind not in EDGE_KINDS:
            raise ValueError(f"edge ({self.i}, {self.j}): kind {self.kind!r} is not one of {EDGE_KINDS}")

    @property
    def trusted(self) -> bool:
        """Whether the pose graph takes the edge as given (odometry, bridge) rather than judging it (skip, loop)."""
        return self.kind in ("odometry", "bridge")
