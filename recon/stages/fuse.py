"""TSDF fusion of RGB-D frames at known poses into a coloured triangle mesh (Open3D ``VoxelBlockGrid``).

Frames are streamed: only the voxel grid stays in memory. Poses are ``T_world_cam`` (camera-to-world,
metres). The mesh comes back in the world frame, metres.

The volume itself (and the Open3D conventions it handles) is ``recon.tsdf.TsdfVolume``.

Pixels that the frames ``fuse.moving_neighbours`` (distances) before and after see through (``recon.dynamic``:
people or objects that moved) are left out, so that they leave no ghosts; after extraction, mesh vertices that a third
of up to ``_GHOST_VIEWS`` views spread over the segment see through (``recon.dynamic.ghost_vertices``: what the mask
missed, and the TSDF's bulges behind silhouettes) are removed with their triangles. Connected pieces of the mesh with
too few triangles (floating specks from depth noise or from outliers seen in a few frames) are removed
(``remove_small_fragments``). A frame whose camera moved less than ``fuse.still_motion`` from the last frame fused adds
a view the TSDF already holds: it is not fused (nor decoded), never two in a row (``_distinct_views``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from recon.config import FuseConfig
from recon.dynamic import DepthView, depth_view, ghost_vertices, moving_pixels
from recon.errors import ReconError
from recon.framecache import FrameCache, valid_depth_pixels
from recon.geometry import invert_pose, rotation_angle_deg
from recon.odometry import subsample_frame
from recon.tsdf import TsdfVolume
from recon.types import Frame, Intrinsics, Mesh

__all__ = [
    "HeldFrames",
    "ProgressCallback",
    "fuse_frames",
    "fuse_main_segment",
    "fusion_frame",
    "remove_small_fragments",
    "triangle_components",
]

logger = logging.getLogger(__name__)

ProgressCallback = Callable[[int, int], None]
"""Called as ``progress(frames_integrated, frames_to_integrate)`` after each integrated frame."""

_GHOST_VIEWS = 60
"""Fused frames (evenly spread) whose depth tests the mesh for ghosts: about 2 s for the kitchen's 390k vertices."""

FrameInput = tuple[np.ndarray, np.ndarray] | Frame
"""(color (H, W, 3) uint8 RGB, depth (H, W) float32 metres, 0 invalid), or a ``recon.types.Frame``."""


# ------------------------------------------------------------------------------------------------ fusion


class HeldFrames:
    """Frames as the fuse stage takes them (``fusion_frame``), held from their first decode by an earlier stage so
    that the fuse stage does not decode them again (a 640 x 480 frame: about 15 ms to decode, 0.51 MiB held at 320 x
    240).

    ``keep`` is a ``FrameCache.on_decode`` hook: it holds each new frame while fewer than ``max_bytes`` are held;
    ``take`` hands a held frame over and lets it go.
    """

    def __init__(self, config: FuseConfig, max_bytes: int) -> None:
        self.config, self.max_bytes, self.nbytes = config, max_bytes, 0
        self._held: dict[int, Frame] = {}

    def keep(self, index: int, frame: Frame) -> None:
        if index not in self._held and self.nbytes < self.max_bytes:
            self._held[index] = held = fusion_frame(frame, self.config)
            self.nbytes += held.color.nbytes + held.depth.nbytes

    def take(self, index: int) -> Frame | None:
        held = self._held.pop(index, None)
        if held is not None:
            self.nbytes -= held.color.nbytes + held.depth.nbytes
        return held


def fusion_frame(frame: Frame, config: FuseConfig) -> Frame:
    """``frame`` as the fuse stage takes it: subsampled to ``config.width`` (``subsample_frame``: its intrinsics
    those of the pixels taken; 0 or a narrower frame: its own size). Depth beyond ``depth_max`` is kept: the volume
    does not integrate it, but the moving-pixel test needs it (a person in front of a far wall is seen through
    only where the wall's depth is there)."""
    width = frame.intrinsics.width
    scale = config.width / width if 0 < config.width < width else 1.0
    color, depth, intrinsics = subsample_frame(frame, scale, np.inf)
    return replace(frame, color=color, depth=depth, intrinsics=intrinsics)


def fuse_main_segment(
    frames: FrameCache,
    frame_indices: np.ndarray,
    poses: np.ndarray,
    intrinsics: Intrinsics,
    config: FuseConfig,
    progress: ProgressCallback | None = None,
    held: HeldFrames | None = None,
) -> tuple[Mesh, dict[str, Any]]:
    """The fuse stage: every ``config.every_kth`` frame of ``frame_indices`` fused at its pose (but those that repeat
    the last fused view, ``config.still_motion``), the mesh in canonical order.

    frames: the sequence's frames (a frame that cannot be decoded is fused blank and reported; each is decoded
    once: the frames within the largest of ``moving_neighbours`` of the one being fused are held here), each
    taken as ``fusion_frame`` makes it (from ``held`` where it is there: the same frame, not decoded again).
    frame_indices: (M,) the main segment's frames; poses: (M, 4, 4) their ``T_world_cam``. Returns the mesh and its
    stats (frames fused, frames skipped as duplicate views, frames without depth, the share of valid depth left out
    as moving, vertices, triangles, unreadable frames, frames decoded here). ReconError for an empty mesh.
    """
    frame_indices, poses = np.asarray(frame_indices), np.asarray(poses)
    considered = range(0, len(frame_indices), max(config.every_kth, 1))
    chosen = _distinct_views(poses, considered, config.still_motion)
    stats: dict[str, Any] = {"frames": len(chosen), "duplicate_views": len(considered) - len(chosen), "no_depth": 0}
    size = (intrinsics.height, intrinsics.width)
    empty = Frame(-1, 0.0, np.zeros((*size, 3), np.uint8), np.zeros(size, np.float32), intrinsics)
    blank = fusion_frame(empty, config)  # what an unreadable frame is fused as

    def fetch(index: int) -> Frame | None:
        frame = held.take(index) if held is not None else None
        if frame is None and (frame := frames.get(index)) is not None:
            frame = fusion_frame(frame, config)
        return frame

    valid = moving = 0
    # A neighbour moves to the nearest fused position, at most every_kth beyond its distance (never two skipped).
    reach = max(config.moving_neighbours, default=0) + max(config.every_kth, 1)
    window = _FrameWindow(fetch, frame_indices, reach)
    fused = np.asarray(chosen)
    view_at = {chosen[k] for k in np.linspace(0, len(chosen) - 1, min(_GHOST_VIEWS, len(chosen))).round().astype(int)}
    views: list[DepthView] = []

    def decoded() -> Iterator[FrameInput]:
        nonlocal valid, moving
        for k in chosen:
            window.advance(k)
            frame = window.get(k)
            if valid_depth_pixels(frame) == 0:
                stats["no_depth"] += 1
            elif frame is not None and config.moving_neighbours:
                if k in view_at:
                    views.append(depth_view(frame, poses[k]))
                others = [
                    (other, poses[p])
                    for p in _neighbours(k, fused, config.moving_neighbours, len(frame_indices))
                    if (other := window.get(p)) is not None
                ]
                mask = moving_pixels(frame, poses[k], others, config.moving_tolerance)
                valid, moving = valid + int(np.count_nonzero(frame.depth > 0)), moving + int(mask.sum())
                frame = replace(frame, depth=np.where(mask, np.float32(0.0), frame.depth))
            yield frame if frame is not None else blank

    # Frames are chosen here, so that skipped frames are never decoded; a voxel seen by the fused frames as often
    # as the threshold asks of every frame considered is seen as often as that.
    threshold = config.weight_threshold * len(chosen) / len(considered)
    once = replace(config, every_kth=1, weight_threshold=threshold, width=0)  # fetch subsampled them
    mesh = fuse_frames(decoded(), poses[chosen], blank.intrinsics, once, progress=progress)
    if mesh.is_empty:
        raise ReconError(
            "fusion produced an empty mesh: check the depth units and fuse.depth_min / fuse.depth_max "
            f"({config.depth_min}-{config.depth_max} m), and that at least fuse.weight_threshold frames see the scene"
        )
    ghosts = ghost_vertices(mesh.vertices, views, config.moving_tolerance) if len(views) >= 3 else None
    if ghosts is not None and ghosts.any():
        mesh = _keep_triangles(mesh, ~ghosts[mesh.triangles].any(axis=1))
        mesh = remove_small_fragments(mesh, config.min_fragment_triangles, config.min_fragment_fraction)
    mesh = mesh.canonical()
    stats.update(vertices=len(mesh.vertices), triangles=len(mesh.triangles), moving_share=moving / max(valid, 1))
    stats["ghost_vertices"] = int(ghosts.sum()) if ghosts is not None else 0
    stats["unreadable"] = {str(f): reason for f, reason in sorted(frames.unreadable.items())}  # fused blank
    stats["decoded"] = frames.decodes  # the others were held
    return mesh, stats


def _distinct_views(poses: np.ndarray, considered: range, still_motion: float) -> list[int]:
    """The positions of ``considered`` to fuse: all but those whose camera (``poses``: (M, 4, 4) T_world_cam,
    metres) moved less than ``still_motion`` metres and ``100 * still_motion`` degrees since the last position
    fused, never two in a row (so at least every other one is fused). ``still_motion`` 0: all of them."""
    chosen: list[int] = []
    skipped_last = False
    for k in considered:
        if still_motion > 0 and chosen and not skipped_last:
            motion = invert_pose(poses[chosen[-1]]) @ poses[k]
            moved_m, moved_deg = np.linalg.norm(motion[:3, 3]), rotation_angle_deg(motion[:3, :3])
            if moved_m < still_motion and moved_deg < 100 * still_motion:
                skipped_last = True
                continue
        chosen.append(k)
        skipped_last = False
    return chosen


def _neighbours(k: int, fused: np.ndarray, distances: list[int], n: int) -> list[int]:
    """The positions ``distances`` before and after position ``k`` (of ``n``), each moved to the nearest of the
    ``fused`` positions (M,) on its side of ``k`` (a skipped frame is not decoded for the moving-pixel test alone)."""
    out = []
    for target in (k + sign * d for d in distances for sign in (-1, 1)):
        if 0 <= target < n:
            side = fused[fused > k] if target > k else fused[fused < k]
            out.append(int(side[np.argmin(np.abs(side - target))]) if len(side) else target)
    return list(dict.fromkeys(out))


class _FrameWindow:
    """The frames at positions k - reach .. k + reach of ``frame_indices`` around the one being fused (position k),
    each decoded once: a frame is read when first asked for and dropped when it falls behind the window. An LRU
    would not do: a frame asked for as the +40 neighbour is asked again as +20, +10, +5 and itself, 40 steps on."""

    def __init__(self, fetch: Callable[[int], Frame | None], frame_indices: np.ndarray, reach: int) -> None:
        self.fetch, self.indices, self.reach = fetch, frame_indices, reach
        self.held: dict[int, Frame | None] = {}

    def advance(self, k: int) -> None:
        for p in [p for p in self.held if p < k - self.reach]:
            del self.held[p]

    def get(self, p: int) -> Frame | None:
        if p not in self.held:
            self.held[p] = self.fetch(int(self.indices[p]))
        return self.held[p]


def fuse_frames(
    frames: Iterable[FrameInput],
    poses: np.ndarray,
    intrinsics: Intrinsics,
    config: FuseConfig | None = None,
    progress: ProgressCallback | None = None,
) -> Mesh:
    """Integrate frames into a TSDF at the given poses and extract the coloured mesh.

    frames: iterable (consumed once, streamed) of (color (H, W, 3) uint8 RGB, depth (H, W) float32 metres,
    0 invalid) or ``Frame`` objects, one per pose. poses: (N, 4, 4) float64 ``T_world_cam``
    (camera-to-world), metres. intrinsics: the pinhole camera of the images (distortion is ignored, with a
    warning). Every ``config.every_kth`` frame is integrated, starting with frame 0.

    Returns the mesh in the world frame (metres) with small fragments removed; an empty ``Mesh`` (and
    a warning) when nothing was observed often enough (``config.weight_threshold`` times, or by half the frames
    when fewer than twice that many are integrated). Raises ValueError when
    the frame count differs from the pose count, or a frame's size differs from the intrinsics.
    """
    config = config if config is not None else FuseConfig()
    poses = _check_poses(poses)
    if intrinsics.distortion and any(intrinsics.distortion):
        logger.warning("fusing images with lens distortion %s as if undistorted", intrinsics.distortion)
    volume = TsdfVolume(
        config.voxel_size,
        config.trunc_voxel_multiplier,
        config.depth_min,
        config.depth_max,
        config.block_resolution,
        config.block_count,
        config.device,
    )
    start = time.perf_counter()
    integrated, skipped = _integrate_stream(volume, frames, poses, intrinsics, config, progress)
    integrate_seconds = time.perf_counter() - start
    if skipped:
        logger.warning(
            "%d of %d frames had no valid depth in [%.2f, %.2f] m",
            skipped,
            integrated + skipped,
            config.depth_min,
            config.depth_max,
        )

    # A recording of a few frames cannot show a voxel weight_threshold times: half its frames must do.
    weight = min(config.weight_threshold, max(1.0, float(np.ceil(integrated / 2))))
    mesh = volume.extract_mesh(weight)
    n_before = len(mesh.triangles)
    mesh = remove_small_fragments(mesh, config.min_fragment_triangles, config.min_fragment_fraction)
    logger.info(
        "fused %d frames in %.2f s (%.1f ms/frame, %d blocks); mesh %d vertices, %d triangles "
        "(%d in small fragments removed); %.2f s in all",
        integrated,
        integrate_seconds,
        1000.0 * integrate_seconds / max(integrated, 1),
        volume.blocks,
        len(mesh.vertices),
        len(mesh.triangles),
        n_before - len(mesh.triangles),
        time.perf_counter() - start,
    )
    if mesh.is_empty:
        logger.warning(
            "fusion produced an empty mesh: check the poses, depth units and depth_min/depth_max "
            "(weight_threshold %.1f needs that many observations per voxel)",
            weight,
        )
    return mesh


def _integrate_stream(
    volume: TsdfVolume,
    frames: Iterable[FrameInput],
    poses: np.ndarray,
    intrinsics: Intrinsics,
    config: FuseConfig,
    progress: ProgressCallback | None,
) -> tuple[int, int]:
    """Integrate every ``every_kth`` frame; returns (frames integrated, frames skipped for lack of depth)."""
    total = len(range(0, len(poses), config.every_kth))
    subsample = 0 < config.width < intrinsics.width
    seen = integrated = skipped = 0
    for index, frame in enumerate(frames):
        seen = index + 1
        if index >= len(poses):
            raise ValueError(f"more frames than poses ({len(poses)})")
        if index % config.every_kth:
            continue
        color, depth = _frame_arrays(frame, intrinsics, index)
        intr = intrinsics
        if subsample:
            taken = fusion_frame(Frame(index, 0.0, color, depth, intrinsics), config)
            color, depth, intr = taken.color, taken.depth, taken.intrinsics
        if volume.integrate(color, depth, poses[index], intr):
            integrated += 1
        else:
            skipped += 1
        if progress is not None:
            progress(integrated + skipped, total)
    if seen != len(poses):
        raise ValueError(f"{seen} frames for {len(poses)} poses")
    return integrated, skipped


def _frame_arrays(frame: FrameInput, intrinsics: Intrinsics, index: int) -> tuple[np.ndarray, np.ndarray]:
    """(color (H, W, 3) uint8, depth (H, W) float32 metres) of a frame, checked against the intrinsics."""
    color, depth = (frame.color, frame.depth) if isinstance(frame, Frame) else frame
    size = (intrinsics.height, intrinsics.width)
    if depth.shape != size or color.shape[:2] != size or color.ndim != 3 or color.shape[2] != 3:
        raise ValueError(
            f"frame {index}: colour {color.shape} / depth {depth.shape} do not match the intrinsics "
            f"({intrinsics.width}x{intrinsics.height})"
        )
    return color, depth


# ----------------------------------------------------------------------------------------- clean-up


def remove_small_fragments(mesh: Mesh, min_triangles: int, min_fraction: float = 0.0) -> Mesh:
    """Drop connected pieces with fewer than ``min_triangles`` triangles or fewer than ``min_fraction`` of the
    largest piece's; vertices no triangle uses are dropped too (indices renumbered, colours kept aligned).

    Pieces are connected through shared vertices (marching cubes shares the vertices of adjacent triangles).
    """
    if mesh.is_empty or (min_triangles <= 1 and min_fraction <= 0):
        return mesh
    labels = triangle_components(mesh.triangles, len(mesh.vertices))
    sizes = np.bincount(labels)
    limit = max(min_triangles, min_fraction * sizes.max())
    keep = sizes[labels] >= limit
    return _keep_triangles(mesh, keep)


def triangle_components(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """(F,) int component label of each triangle (F, 3), components joined by shared vertices."""
    rows = np.concatenate([triangles[:, 0], triangles[:, 1]])
    cols = np.concatenate([triangles[:, 1], triangles[:, 2]])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_vertices, n_vertices))
    _, vertex_labels = connected_components(graph, directed=False)
    return vertex_labels[triangles[:, 0]]


def _keep_triangles(mesh: Mesh, keep: np.ndarray) -> Mesh:
    triangles = mesh.triangles[keep]
    used = np.zeros(len(mesh.vertices), dtype=bool)
    used[triangles.ravel()] = True
    new_index = np.cumsum(used) - 1
    return Mesh(mesh.vertices[used], new_index[triangles].astype(np.int64), mesh.colors[used])


# ------------------------------------------------------------------------------------------- checking


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (N, 4, 4) T_world_cam, got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses contain NaN or infinite values")
    return poses
