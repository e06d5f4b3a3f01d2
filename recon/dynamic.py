"""Depth of moving things: pixels that other frames of the registered sequence see through.

A static surface point of frame f, seen from another registered frame n, is either visible there (n's depth at its
pixel agrees with its distance) or hidden behind something nearer (n's depth is smaller). n's depth can only be
*larger* than the point's distance, i.e. n looked through the point at a surface behind it, if the point was not
there when n was taken: a person or object that moved (free-space violation, as in dynamic-scene fusion). Such
pixels are left out of fusion, so that people walking through the view leave no ghosts in the mesh.

Depth edges, depth noise and small pose errors also put n's depth a little beyond a static point, so a violation
needs it to lie ``tolerance`` metres (or ``tolerance_rel`` of the distance) beyond; one frame that sees through a
pixel makes it moving.

What the mask misses (a mover that no neighbour frame happens to see through, in a crowd) leaves a ghost in the mesh,
which the same test finds afterwards on the mesh's vertices (``ghost_vertices``): a ghost lies where many views of
the whole recording see through it, a static surface where almost none do.
"""

from __future__ import annotations

import cv2
import numpy as np

from recon.geometry import (
    backproject,
    invert_pose,
    nearest_indices,
    nearest_pixels,
    sampled_intrinsics,
    transform_points,
)
from recon.types import Frame, Intrinsics

__all__ = ["DepthView", "depth_view", "ghost_vertices", "moving_pixels"]

_GRID_COLUMNS = 80
"""Columns of the test grid by default (a moving person is tens of columns wide in any view that matters)."""


def moving_pixels(
    frame: Frame,
    T_world_frame: np.ndarray,
    others: list[tuple[Frame, np.ndarray]],
    tolerance: float = 0.1,
    tolerance_rel: float = 0.05,
    stride: int | None = None,
) -> np.ndarray:
    """(H, W) bool: ``frame``'s valid depth pixels that some frame of ``others`` sees through.

    T_world_frame / the poses in ``others``: (4, 4) ``T_world_cam``, camera-to-world, metres. A pixel is tested on a
    grid every ``stride`` pixels (its block of stride x stride pixels shares the verdict; default: an 80-column grid,
    8 pixels at 640 x 480, about 5 ms for 8 other frames here); it is moving when, moved into another frame, it lands
    inside that image on valid depth farther than its own distance by more than
    ``max(tolerance, tolerance_rel * distance)``.
    """
    h, w = frame.depth.shape
    stride = stride if stride is not None else max(1, round(w / _GRID_COLUMNS))
    points, pixels = _grid_points(frame, stride)
    moving = np.zeros(len(points), dtype=bool)
    for other, T_world_other in others:
        q = transform_points(invert_pose(T_world_other) @ T_world_frame, points)
        row, col, inside = nearest_pixels(q, other.intrinsics, *other.depth.shape)
        seen = other.depth[row, col].astype(np.float64)
        z = q[inside, 2]
        behind = (seen > 0) & np.isfinite(seen) & (seen > z + np.maximum(tolerance, tolerance_rel * z))
        hits = np.flatnonzero(inside)[behind]
        moving[hits] = True
    coarse = np.zeros(((h + stride - 1) // stride, (w + stride - 1) // stride), np.uint8)
    coarse[pixels[moving, 0] // stride, pixels[moving, 1] // stride] = 1
    mask = cv2.resize(coarse, (coarse.shape[1] * stride, coarse.shape[0] * stride), interpolation=cv2.INTER_NEAREST)
    return (mask[:h, :w] > 0) & (frame.depth > 0)


def _grid_points(frame: Frame, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) camera points of the valid depth on the ``stride`` grid and their (N, 2) (row, col) pixels."""
    points, flat = backproject(frame.depth, frame.intrinsics, stride)
    return points, np.stack(np.divmod(flat, frame.depth.shape[1]), axis=1)


DepthView = tuple[np.ndarray, Intrinsics, np.ndarray]
"""(depth (h, w) float32 metres, 0 invalid; its intrinsics; ``T_world_cam`` (4, 4)): a small view for
``ghost_vertices``."""

_VIEW_COLUMNS = 160
"""Columns of a ``depth_view`` (each pixel the nearest depth of its block of the frame)."""


def depth_view(frame: Frame, T_world_cam: np.ndarray, columns: int = _VIEW_COLUMNS) -> DepthView:
    """``frame``'s depth shrunk to ``columns`` columns for ``ghost_vertices``, each pixel the *nearest* valid depth of
    its block: a vertex counts as seen through only where the whole block lies beyond it, so a static surface's
    silhouette is never taken for free space."""
    h, w = frame.depth.shape
    factor = max(1, int(np.ceil(w / columns)))
    depth = np.where(frame.depth > 0, frame.depth, np.inf).astype(np.float32)
    near = cv2.erode(depth, np.ones((factor, factor), np.uint8), borderType=cv2.BORDER_REPLICATE)
    rows, cols = nearest_indices(h, h // factor), nearest_indices(w, w // factor)
    small = near[np.ix_(rows, cols)]
    small[~np.isfinite(small)] = 0.0
    return small, sampled_intrinsics(frame.intrinsics, rows, cols), np.asarray(T_world_cam, dtype=np.float64)


def ghost_vertices(
    vertices: np.ndarray,
    views: list[DepthView],
    tolerance: float = 0.1,
    tolerance_rel: float = 0.05,
    min_share: float = 1 / 3,
    min_views: int = 3,
) -> np.ndarray:
    """(V,) bool: the ``vertices`` (world frame, metres) that a good share of the ``views`` that can tell see through.

    A view can tell where the vertex lands inside it on valid depth that is not nearer than the vertex (by the
    tolerance: nearer is an occluder, which says nothing); it sees through where that depth lies more than
    ``max(tolerance, tolerance_rel * distance)`` beyond. A ghost is seen through by at least ``min_share`` of at
    least ``min_views`` such views (not most: the views near the time it was fused still show the object there).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    telling = np.zeros(len(vertices), dtype=np.int32)
    through = np.zeros(len(vertices), dtype=np.int32)
    for depth, intrinsics, T_world_cam in views:
        q = transform_points(invert_pose(T_world_cam), vertices)
        row, col, inside = nearest_pixels(q, intrinsics, *depth.shape)
        seen = depth[row, col].astype(np.float64)
        z = q[inside, 2]
        margin = np.maximum(tolerance, tolerance_rel * z)
        idx = np.flatnonzero(inside)
        tells = (seen > 0) & (seen >= z - margin)
        telling[idx[tells]] += 1
        through[idx[tells & (seen > z + margin)]] += 1
    return (telling >= min_views) & (through >= min_share * np.maximum(telling, 1))
