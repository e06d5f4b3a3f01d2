"""Pictures of the fused mesh for the report, rendered on the CPU: no GPU, no display, no EGL.

Open3D's ``RaycastingScene`` (Embree on the CPU) casts one orthographic ray per pixel (2 x 2 per output pixel,
averaged); the shading is numpy. Back faces are skipped (the ray is cast on past them), so a room fused from
the inside is seen through its near walls, as a cut-away. The views (``VIEWS``): from above, two obliques from
opposite sides, and the first oblique again in plain grey shaded by the surface normals (the geometry without
its colour).

"Up" is a guess from the camera poses (``ViewFrame.from_poses``): handheld and robot cameras are held about
level, so the mean of their image-down axes is gravity. The same frame orients the report's top-view plots.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from recon.types import Mesh

__all__ = ["MESH_NOTE", "VIEWS", "MeshScene", "MeshView", "ViewFrame", "encode_png", "render_view", "render_views"]

logger = logging.getLogger(__name__)

_MISS = np.uint32(0xFFFFFFFF)  # RaycastingScene's INVALID_ID
_BACKGROUND = np.array([1.0, 1.0, 1.0], dtype=np.float32)
_BACKFACE_PASSES = 3

MESH_NOTE = (
    "The fused mesh (mesh.ply), rendered on the CPU. Where we would look at the back of a surface (a near wall "
    "seen from outside the room) we look through it, so rooms appear cut away."
)
"""What the report page says above the views."""


@dataclass(frozen=True)
class ViewFrame:
    """Three orthonormal world directions (3,): ``up`` (against gravity), ``east`` and ``north`` horizontal.

    ``north`` is the first camera's viewing direction made horizontal, so top views show the start of the
    trajectory looking up the page.
    """

    up: np.ndarray
    east: np.ndarray
    north: np.ndarray

    @staticmethod
    def from_poses(poses: np.ndarray | None) -> ViewFrame:
        """The frame of (N, 4, 4) ``T_world_cam`` poses (NaN rows ignored): up is minus the mean camera y axis
        (OpenCV cameras: y points down the image). Without usable poses: the world's -y up, +z north."""
        up, look = np.array([0.0, -1.0, 0.0]), np.array([0.0, 0.0, 1.0])
        if poses is not None and len(poses):
            R = np.asarray(poses, dtype=np.float64)[:, :3, :3]
            R = R[np.all(np.isfinite(R), axis=(1, 2))]
            down = R[:, :, 1].mean(axis=0) if len(R) else np.zeros(3)
            if np.linalg.norm(down) > 0.3:  # cameras that roll all the way round give no clear up
                up = -down / np.linalg.norm(down)
            if len(R):
                look = R[0, :, 2]
        north = look - up * (look @ up)
        if np.linalg.norm(north) < 1e-6:  # the first camera looks straight up or down
            north = np.eye(3)[int(np.argmin(np.abs(up)))]
            north = north - up * (north @ up)
        north = north / np.linalg.norm(north)
        return ViewFrame(up, np.cross(north, up), north)

    def horizontal(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) (east, north) coordinates of (N, 3) world points, metres: a top view."""
        return np.stack([points @ self.east, points @ self.north], axis=1)


@dataclass(frozen=True)
class MeshView:
    """A viewpoint: the camera looks down by ``elevation_deg`` from the horizontal, from the compass bearing
    ``azimuth_deg`` (0: from the south, looking north; 90: from the west). ``shading``: ``color`` (the mesh's
    vertex colours) or ``normals`` (grey, lit by the surface normals)."""

    name: str
    caption: str
    elevation_deg: float
    azimuth_deg: float = 0.0
    shading: str = "color"

    def direction(self, frame: ViewFrame) -> np.ndarray:
        """(3,) unit viewing direction (from the camera into the scene), world frame."""
        el, az = np.radians(self.elevation_deg), np.radians(self.azimuth_deg)
        horizontal = np.cos(az) * frame.north + np.sin(az) * frame.east
        return np.cos(el) * horizontal - np.sin(el) * frame.up


VIEWS = (
    MeshView("top", "From above", 90.0),
    MeshView("oblique-a", "Oblique, from one side", 40.0, 35.0),
    MeshView("oblique-b", "Oblique, from the opposite side", 40.0, 215.0),
    MeshView("normals", "Geometry only: grey, shaded by the surface normals", 40.0, 35.0, "normals"),
)


def render_views(
    mesh: Mesh, frame: ViewFrame, views: tuple[MeshView, ...] = VIEWS, size: tuple[int, int] = (640, 480)
) -> dict[str, np.ndarray]:
    """Each view's picture of ``mesh`` (world frame, metres): name -> (H, W, 3) uint8 RGB, ``size`` = (W, H).
    An empty mesh gives no pictures."""
    if mesh.is_empty:
        return {}
    scene = MeshScene(mesh)
    # Views from one direction one after the other: the scene keeps only the last direction's ray hits.
    by_direction = sorted(views, key=lambda view: (view.elevation_deg, view.azimuth_deg))
    images = {view.name: render_view(scene, view, frame, size) for view in by_direction}
    return {view.name: images[view.name] for view in views}


def render_view(scene: MeshScene, view: MeshView, frame: ViewFrame, size: tuple[int, int]) -> np.ndarray:
    """One view: (H, W, 3) uint8 RGB, the mesh framed to fill it (orthographic), white background."""
    width, height = size
    d = view.direction(frame)
    # The image's up is the world's up, except from straight above, where it is north.
    hint = frame.north if abs(d @ frame.up) > 0.99 else frame.up
    right = np.cross(d, hint)
    right /= np.linalg.norm(right)
    image_up = np.cross(right, d)
    origins = _ray_origins(scene.frame_points, d, right, image_up, 2 * width, 2 * height)
    rgb = scene.shade(origins, d, view.shading, right, image_up)
    rgb = rgb.reshape(height, 2, width, 2, 3)
    rgb = 0.25 * (rgb[:, 0, :, 0] + rgb[:, 0, :, 1] + rgb[:, 1, :, 0] + rgb[:, 1, :, 1])  # 2 x 2 supersampling
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an (H, W, 3) uint8 RGB image."""
    import cv2

    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} image as PNG")
    return data.tobytes()


def _ray_origins(
    points: np.ndarray, d: np.ndarray, right: np.ndarray, image_up: np.ndarray, width: int, height: int
) -> np.ndarray:
    """(height * width, 3) float32 ray origins, row-major from the top-left, on a plane in front of ``points``
    (M, 3) perpendicular to ``d``, spaced so that the points' central 99.6% (with a margin) fills the image."""
    u, v, depth = points @ right, points @ image_up, points @ d
    (u0, u1), (v0, v1) = np.percentile(u, [0.2, 99.8]), np.percentile(v, [0.2, 99.8])
    pitch = 1.06 * max((u1 - u0) / width, (v1 - v0) / height, 1e-9)  # metres per pixel
    cols = (np.arange(width) - (width - 1) / 2.0) * pitch + (u0 + u1) / 2.0
    rows = ((height - 1) / 2.0 - np.arange(height)) * pitch + (v0 + v1) / 2.0
    corner = (depth.min() - 1.0) * d
    row_start = (rows[:, None] * image_up + corner).astype(np.float32)  # (height, 3)
    col_step = (cols[:, None] * right).astype(np.float32)  # (width, 3)
    return (row_start[:, None, :] + col_step[None, :, :]).reshape(-1, 3)


class MeshScene:
    """A mesh in Embree's ray caster, with its face normals and colours."""

    def __init__(self, mesh: Mesh) -> None:
        import open3d as o3d

        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        triangles = np.asarray(mesh.triangles, dtype=np.int64)
        self.triangles = triangles
        self.colors = None if mesh.colors is None else np.asarray(mesh.colors, dtype=np.float32)
        a, b, c = (vertices[triangles[:, k]] for k in range(3))
        normals = np.cross(b - a, c - a)
        self.normals = (normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)).astype(np.float32)
        # Framing from a sample of the vertices: enough for percentiles, cheap for millions of them.
        step = max(1, len(vertices) // 200_000)
        self.frame_points = vertices[::step]
        self._rays = o3d.t.geometry.RaycastingScene()
        self._rays.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32))
        )
        self._o3d = o3d
        self._hits: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def _first_front_hits(self, origins: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per ray from ``origins`` (R, 3) float32 along ``d``: the first front-facing triangle hit (-1: none)
        and its barycentric (u, v), (R, 2) float32."""
        n = len(origins)
        prim, uv = np.full(n, -1, dtype=np.int64), np.zeros((n, 2), dtype=np.float32)
        todo, start = np.arange(n), origins
        eps = 1e-5 * max(float(np.ptp(self.frame_points, axis=0).max()), 1e-3)
        for _ in range(_BACKFACE_PASSES + 1):
            rays = np.empty((len(start), 6), dtype=np.float32)
            rays[:, :3], rays[:, 3:] = start, d
            hits = self._rays.cast_rays(self._o3d.core.Tensor(rays))
            ids = hits["primitive_ids"].numpy().astype(np.int64)
            hit = np.flatnonzero(ids != _MISS)
            facing = self.normals[ids[hit]] @ d.astype(np.float32)
            front, back = hit[facing < 0.0], hit[facing >= 0.0]
            prim[todo[front]] = ids[front]
            uv[todo[front]] = hits["primitive_uvs"].numpy()[front]
            if not len(back):
                break
            t = hits["t_hit"].numpy()[back]
            start = start[back] + ((t + eps)[:, None] * d).astype(np.float32)
            todo = todo[back]
        return prim, uv

    def shade(
        self, origins: np.ndarray, d: np.ndarray, shading: str, right: np.ndarray, image_up: np.ndarray
    ) -> np.ndarray:
        """(R, 3) float32 RGB in [0, 1] along the rays from ``origins`` (R, 3) in direction ``d`` (3,)."""
        key = (tuple(np.round(d, 9)), len(origins), float(origins[0, 0]))
        if key not in self._hits:  # the grey view looks from where a coloured one did: one cast for both
            self._hits = {key: self._first_front_hits(origins, d)}
        prim, uv = self._hits[key]
        out = np.empty((len(origins), 3), dtype=np.float32)
        out[:] = _BACKGROUND
        hit = np.flatnonzero(prim >= 0)
        if not len(hit):
            return out
        faces = prim[hit]
        normals = self.normals[faces]
        light = _unit(-d + 0.5 * image_up - 0.35 * right).astype(np.float32)  # over the viewer's left shoulder
        lambert = np.clip(normals @ light, 0.0, 1.0)
        facing = np.clip(-(normals @ d.astype(np.float32)), 0.0, 1.0)
        if shading == "normals" or self.colors is None:
            grey = np.clip(0.18 + 0.62 * lambert + 0.2 * facing, 0.0, 1.0)
            out[hit] = grey[:, None] * np.array([0.86, 0.86, 0.84], dtype=np.float32)
            return out
        u, v = uv[hit, 0:1], uv[hit, 1:2]
        corners = self.triangles[faces]
        albedo = (1.0 - u - v) * self.colors[corners[:, 0]] + u * self.colors[corners[:, 1]]
        albedo += v * self.colors[corners[:, 2]]
        out[hit] = np.clip(albedo * (0.62 + 0.28 * lambert + 0.1 * facing)[:, None], 0.0, 1.0)
        return out


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)
