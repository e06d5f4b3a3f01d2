"""Synthetic RGB-D sequences with exact ground truth: a textured room seen by a looping camera.

The scene is a closed room (floor, ceiling, four walls; 6 x 5 x 3 m by default) with furniture made of
boxes (a table with legs and objects on it, a shelf unit with items, a cabinet, stacked and rotated cubes,
a leaning board, a picture frame, a ceiling lamp). Every planar face carries its own procedural texture,
evaluated at the world hit point in the face's 2D parameterisation (metres), so a surface point has the same
colour in every view: patterns (checker, stripes, bricks, dots, blobs, marble) with per-cell brightness,
modulated by multi-scale value noise from 0.5 m down to 4 mm so that features exist at every scale.
Shading is a fixed Lambertian term of the face normal only (no view dependence). Octaves and pattern edges
finer than about two pixels are faded out (the texture's footprint-aware filtering), which keeps images
free of aliasing so that colours stay consistent between views.

World frame: metres, z up, floor at z = 0, room centred on the origin in x and y. Cameras follow the
``recon.types`` conventions: poses are ``T_world_cam`` (camera-to-world), OpenCV axes (x right, y down,
z forward). Depth is the z coordinate in the camera frame (not the ray length), float32 metres, 0 invalid.

Rendering uses Open3D's ``RaycastingScene``. Open3D puts pixel centres at ``u + 0.5``; ``recon`` puts them at
integer ``u`` (see ``recon.geometry.pixel_grid``), so the principal point is shifted by half a pixel when
the rays are made.
"""

from __future__ import annotations

import colorsys
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from recon.errors import ConfigError
from recon.geometry import backproject, invert_pose, make_pose, transform_points
from recon.types import Intrinsics, Sequence, Trajectory

logger = logging.getLogger(__name__)

DEFAULT_INTRINSICS = Intrinsics(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
"""The Kinect-like default camera at 640 x 480; other image sizes use it scaled."""

ROOM_SIZE = (6.0, 5.0, 3.0)
"""Room extent in metres along world x, y, z: x in [-3, 3], y in [-2.5, 2.5], z in [0, 3]."""

PATTERNS = ("checker", "stripes", "bricks", "dots", "blobs", "marble")

_LIGHT = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
_DETAIL_WAVELENGTHS = 0.5 * 0.5 ** np.arange(8)  # metres: 0.5 m ... 3.9 mm
_MISS = np.uint32(0xFFFFFFFF)


# --------------------------------------------------------------------------------------------------------------
# Configuration and results


@dataclass(frozen=True)
class SyntheticConfig:
    """Settings of a synthetic sequence.

    The camera orbits the room centre on an ellipse (``path_radii`` metres along world x and y, at
    ``camera_height`` +- ``height_amplitude``), looking at a target near the centre that wobbles by
    ``look_jitter`` metres, with a small roll of ``roll_amplitude_deg``. The loop phase advances
    ``deg_per_frame`` degrees per frame, so the path closes exactly after ``frames_per_loop`` frames
    (360 by default: about 2 cm and 0.7-1.5 deg of camera motion per frame). Everything varying along the
    path is periodic in the loop phase, so frame ``frames_per_loop`` has frame 0's pose.

    ``intrinsics`` defaults to ``DEFAULT_INTRINSICS`` scaled to ``width`` x ``height``; when given, its size
    must match. ``depth_noise_std`` (metres at 1 m, growing with depth squared like a structured-light
    sensor) and ``max_depth`` (metres; farther pixels become 0) are off by default. ``seed`` drives the
    textures, the furniture's small random placement and size changes, and the depth noise.
    """

    n_frames: int = 120
    width: int = 640
    height: int = 480
    intrinsics: Intrinsics | None = None
    seed: int = 0
    fps: float = 30.0
    deg_per_frame: float = 1.0
    start_phase_deg: float = 0.0
    path_radii: tuple[float, float] = (1.35, 1.05)
    camera_height: float = 1.4
    height_amplitude: float = 0.1
    look_target: tuple[float, float, float] = (0.0, 0.0, 0.8)
    look_jitter: float = 0.15
    roll_amplitude_deg: float = 3.0
    depth_noise_std: float = 0.0
    max_depth: float | None = None
    shading: float = 0.25

    def __post_init__(self) -> None:
        if self.n_frames < 1:
            raise ConfigError(f"synthetic n_frames must be >= 1, got {self.n_frames}")
        if self.width < 2 or self.height < 2:
            raise ConfigError(f"synthetic image size must be at least 2x2, got {self.width}x{self.height}")
        if self.intrinsics is not None and (self.intrinsics.width, self.intrinsics.height) != (
            self.width,
            self.height,
        ):
            raise ConfigError(
                f"synthetic intrinsics are for {self.intrinsics.width}x{self.intrinsics.height} images, "
                f"but width x height is {self.width}x{self.height}"
            )
        if self.intrinsics is not None and any(self.intrinsics.distortion or ()):
            raise ConfigError("synthetic intrinsics must have no lens distortion (the renderer is a pinhole)")
        if self.fps <= 0:
            raise ConfigError(f"synthetic fps must be > 0, got {self.fps}")
        if self.deg_per_frame <= 0:
            raise ConfigError(f"synthetic deg_per_frame must be > 0, got {self.deg_per_frame}")
        if self.depth_noise_std < 0:
            raise ConfigError(f"synthetic depth_noise_std must be >= 0, got {self.depth_noise_std}")
        if self.max_depth is not None and self.max_depth <= 0:
            raise ConfigError(f"synthetic max_depth must be > 0 or None, got {self.max_depth}")
        if not 0.0 <= self.shading <= 1.0:
            raise ConfigError(f"synthetic shading must be in [0, 1], got {self.shading}")
        rx, ry = self.path_radii
        if not (0 < rx < ROOM_SIZE[0] / 2 - 0.5 and 0 < ry < ROOM_SIZE[1] / 2 - 0.5):
            raise ConfigError(f"synthetic path_radii {self.path_radii} leave the room or are not positive")

    @property
    def camera(self) -> Intrinsics:
        """The camera's intrinsics for ``width`` x ``height`` images."""
        if self.intrinsics is not None:
            return self.intrinsics
        return DEFAULT_INTRINSICS.scaled(self.width, self.height)

    @property
    def frames_per_loop(self) -> float:
        """Frames for one full loop of the path (360 / ``deg_per_frame``)."""
        return 360.0 / self.deg_per_frame


@dataclass
class SyntheticSequence:
    """A rendered synthetic sequence with exact ground truth.

    colors: (N, H, W, 3) uint8 RGB. depths: (N, H, W) float32 metres along the optical axis, 0 invalid.
    poses: (N, 4, 4) float64 ground-truth ``T_world_cam`` (camera-to-world), metres.
    timestamps: (N,) float64 seconds (``fps`` Hz, from 0). surface_vertices: (V, 3) float64 world metres and
    surface_triangles: (F, 3) int64 of the scene's reference surface (every face, seen or not).
    """

    colors: np.ndarray
    depths: np.ndarray
    poses: np.ndarray
    timestamps: np.ndarray
    intrinsics: Intrinsics
    surface_vertices: np.ndarray
    surface_triangles: np.ndarray
    config: SyntheticConfig = field(default_factory=SyntheticConfig)

    def __len__(self) -> int:
        return len(self.timestamps)

    def to_sequence(self, name: str | None = None) -> Sequence:
        """An in-memory ``recon.types.Sequence`` over these frames, with the ground-truth trajectory."""
        colors, depths = self.colors, self.depths
        return Sequence(
            name=name or f"synthetic-seed{self.config.seed}",
            format="synthetic",
            intrinsics=self.intrinsics,
            timestamps=self.timestamps.copy(),
            load=lambda i: (colors[i], depths[i]),
            ground_truth=Trajectory(self.timestamps.copy(), self.poses.copy()),
            source="recon.synthetic",
        )

    def surface_mesh(self) -> o3d.t.geometry.TriangleMesh:
        """The reference surface as an Open3D tensor mesh (world frame, metres)."""
        return _to_o3d_mesh(self.surface_vertices, self.surface_triangles)

    def observed_points(self, stride: int = 4) -> np.ndarray:
        """(M, 3) world points, metres, of every ``stride``-th valid depth pixel of every frame.

        The part of the reference surface the camera actually saw, e.g. for completeness metrics.
        """
        chunks = []
        for depth, pose in zip(self.depths, self.poses, strict=True):
            points, _ = backproject(depth, self.intrinsics, stride=stride)
            chunks.append(transform_points(pose, points))
        return np.concatenate(chunks) if chunks else np.zeros((0, 3))


# --------------------------------------------------------------------------------------------------------------
# Scene


@dataclass
class FaceTable:
    """Per-face data of the scene's planar rectangles (M faces), world frame, metres.

    origin: (M, 3) a corner; axis_u, axis_v: (M, 3) orthonormal in-plane axes of the texture
    parameterisation (uv = ((p - origin) . axis_u, (p - origin) . axis_v)); normal: (M, 3) unit, facing the
    free space. pattern: (M,) index into ``PATTERNS``; color_a, color_b: (M, 3) RGB in [0, 1] (dark, light);
    period: (M,) pattern period in metres; angle: (M,) pattern rotation in radians; tint: (M, 3) colour
    direction of the low-frequency colour noise; seed: (M,) uint32 noise seed.
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    normal: np.ndarray
    pattern: np.ndarray
    color_a: np.ndarray
    color_b: np.ndarray
    period: np.ndarray
    angle: np.ndarray
    tint: np.ndarray
    seed: np.ndarray


@dataclass
class SyntheticScene:
    """The textured room: triangles for ray casting plus the face table for texturing.

    vertices: (V, 3) float64 world metres. triangles: (F, 3) int64. triangle_face: (F,) int64 row of
    ``faces`` each triangle belongs to (two triangles per face).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    triangle_face: np.ndarray
    faces: FaceTable
    seed: int = 0
    _raycaster: o3d.t.geometry.RaycastingScene | None = field(default=None, repr=False)

    def to_mesh(self) -> o3d.t.geometry.TriangleMesh:
        """The geometry as an Open3D tensor mesh (world frame, metres)."""
        return _to_o3d_mesh(self.vertices, self.triangles)

    @property
    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        if self._raycaster is None:
            rc = o3d.t.geometry.RaycastingScene()
            rc.add_triangles(
                o3d.core.Tensor(self.vertices.astype(np.float32)),
                o3d.core.Tensor(self.triangles.astype(np.uint32)),
            )
            self._raycaster = rc
        return self._raycaster

    def render(
        self, T_world_cam: np.ndarray, intrinsics: Intrinsics, shading: float = 0.25
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render one view: colour (H, W, 3) uint8 RGB and depth (H, W) float32 metres along z, 0 = no hit.

        T_world_cam: (4, 4) camera-to-world pose, OpenCV axes. ``shading`` in [0, 1] is the strength of the
        fixed Lambertian term (0: flat albedo).
        """
        w, h = intrinsics.width, intrinsics.height
        K = intrinsics.K.copy()
        K[0, 2] += 0.5  # Open3D's pixel centres are at u + 0.5
        K[1, 2] += 0.5
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(invert_pose(T_world_cam)), w, h
        )
        hits = self.raycaster.cast_rays(rays)
        t_hit = hits["t_hit"].numpy().reshape(-1).astype(np.float64)
        prim = hits["primitive_ids"].numpy().reshape(-1)
        dirs = rays.numpy().reshape(-1, 6)[:, 3:].astype(np.float64)

        depth = np.zeros(h * w, dtype=np.float32)
        color = np.zeros((h * w, 3), dtype=np.uint8)
        hit = np.isfinite(t_hit) & (prim != _MISS)
        if hit.any():
            t, d = t_hit[hit], dirs[hit]
            z = t * (d @ T_world_cam[:3, 2])  # depth along the optical axis
            points = T_world_cam[:3, 3] + t[:, None] * d
            face = self.triangle_face[prim[hit].astype(np.int64)]
            unit = d / np.linalg.norm(d, axis=1, keepdims=True)
            cos = np.abs(np.einsum("ij,ij->i", unit, self.faces.normal[face]))
            f = 0.5 * (intrinsics.fx + intrinsics.fy)
            footprint = z / (f * np.maximum(cos, 0.2))  # metres per pixel on the surface
            depth[hit] = z.astype(np.float32)
            color[hit] = shade_points(self.faces, face, points, footprint, shading)
        return color.reshape(h, w, 3), depth.reshape(h, w)


@dataclass(frozen=True)
class _Box:
    """An oriented box: centre (3,) and full size (3,) in metres, rotation R (3, 3) box-to-world."""

    center: np.ndarray
    size: np.ndarray
    R: np.ndarray
    bottom: bool = True  # False: leave out the face at local -z (resting on something, never seen)


def make_scene(seed: int = 0) -> SyntheticScene:
    """The textured room of ``seed``: same furniture layout for every seed, with small random changes
    in sizes, positions and orientations, and different textures.
    """
    rng = np.random.default_rng([seed, 0x5EED])
    boxes = _furniture(rng)
    builder = _SceneBuilder(rng)
    builder.add_room()
    for box in boxes:
        builder.add_box(box, builder.random_material())
    return builder.build(seed)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _group(parts: list[_Box], yaw: float, offset: tuple[float, float, float]) -> list[_Box]:
    """Move boxes given in a group frame by a rotation ``yaw`` about world z, then ``offset`` (metres)."""
    R = _rot_z(yaw)
    t = np.asarray(offset, dtype=np.float64)
    return [_Box(R @ b.center + t, b.size, R @ b.R, b.bottom) for b in parts]


def _box(center: tuple[float, ...], size: tuple[float, ...], R: np.ndarray | None = None, bottom: bool = True) -> _Box:
    return _Box(np.asarray(center, float), np.asarray(size, float), np.eye(3) if R is None else R, bottom)


def _standing(x: float, y: float, z0: float, size: tuple[float, float, float], yaw: float) -> _Box:
    """A box resting on the horizontal surface at height z0 (its bottom face left out)."""
    return _box((x, y, z0 + size[2] / 2), size, _rot_z(yaw), bottom=False)


def _furniture(rng: np.random.Generator) -> list[_Box]:
    """The furniture boxes, world frame. The camera path (an ellipse of radii <= 1.9 x 1.5 m at 1.3-1.5 m
    height) stays clear of all of them; nothing is coplanar with a visible face of something else.
    """

    def j(scale: float) -> float:
        return float(rng.uniform(-scale, scale))

    boxes: list[_Box] = []
    # Table in the middle: top, four legs, three objects on it.
    tw, td, th = 1.3 + j(0.1), 0.8 + j(0.06), 0.72 + j(0.03)
    table = [_box((0, 0, th + 0.025), (tw, td, 0.05))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            table.append(_standing(sx * (tw / 2 - 0.08), sy * (td / 2 - 0.08), 0.0, (0.06, 0.06, th), 0.0))
    top = th + 0.05
    table.append(_standing(-0.3 + j(0.05), 0.1 + j(0.05), top, (0.32, 0.22, 0.16), 0.5 + j(0.3)))
    table.append(_standing(0.3 + j(0.05), -0.15 + j(0.05), top, (0.16, 0.16, 0.30), -0.3 + j(0.3)))
    tilt = _rot_z(1.2 + j(0.3)) @ _rot_x(0.35)
    table.append(_box((0.35 + j(0.03), 0.22 + j(0.03), top + 0.03), (0.26, 0.14, 0.08), tilt))
    boxes += _group(table, np.radians(8 + j(5)), (0.1 + j(0.05), -0.05 + j(0.05), 0.0))

    # Shelf unit against the +x wall (2 cm gap), open towards -x: sides, back, five boards, items.
    sw, sd, sh = 1.6, 0.4, 2.0
    shelf = [_standing(s * (sw / 2 - 0.015), 0, 0.0, (0.03, sd, sh), 0.0) for s in (-1, 1)]
    shelf.append(_standing(0, sd / 2 - 0.01, 0.0, (sw - 0.02, 0.015, sh - 0.01), 0.0))
    board_z = (0.08, 0.52, 0.97, 1.42, 1.935)
    for z in board_z:
        shelf.append(_standing(0, 0.005, z, (sw - 0.04, sd - 0.01, 0.025), 0.0))
    for z in board_z[:-1]:
        x = -0.55
        while x < 0.55:
            w = float(rng.uniform(0.12, 0.3))
            hgt = float(rng.uniform(0.12, 0.34))
            shelf.append(_standing(x + w / 2, -0.02 + j(0.04), z + 0.025, (w, 0.22, hgt), j(0.2)))
            x += w + float(rng.uniform(0.05, 0.2))
    boxes += _group(shelf, -np.pi / 2, (ROOM_SIZE[0] / 2 - 0.02 - sd / 2, 0.5 + j(0.2), 0.0))

    # Cabinet against the -y wall with a rotated cube on it.
    cw, cd, ch = 1.6 + j(0.1), 0.45, 0.9 + j(0.05)
    cy = -ROOM_SIZE[1] / 2 + 0.02 + cd / 2
    boxes.append(_standing(-0.8, cy, 0.0, (cw, cd, ch), 0.0))
    boxes.append(_standing(-0.6 + j(0.2), cy, ch, (0.3, 0.3, 0.3), 0.6 + j(0.2)))
    boxes.append(_standing(-1.2 + j(0.1), cy + 0.05, ch, (0.2, 0.12, 0.4), 0.2 + j(0.2)))

    # Cubes of various sizes and orientations.
    boxes.append(_standing(-2.35 + j(0.05), 1.9 + j(0.05), 0.0, (0.7, 0.6, 0.65), np.radians(20 + j(10))))
    boxes.append(_standing(-2.4 + j(0.05), -1.9 + j(0.05), 0.0, (0.55, 0.55, 0.5), np.radians(-10 + j(10))))
    boxes.append(_standing(-2.4 + j(0.05), -1.9 + j(0.05), 0.5, (0.35, 0.35, 0.35), np.radians(35 + j(10))))
    boxes.append(_standing(1.9 + j(0.05), -1.95 + j(0.05), 0.0, (0.8, 0.5, 0.45), np.radians(-15 + j(10))))
    boxes.append(_standing(0.6 + j(0.1), 2.1 + j(0.05), 0.0, (0.4, 0.4, 1.1), np.radians(10 + j(10))))
    boxes.append(_standing(1.8 + j(0.1), 2.05 + j(0.05), 0.0, (0.9, 0.5, 0.75), np.radians(-5 + j(5))))
    boxes.append(_standing(-0.9 + j(0.1), 2.15 + j(0.05), 0.0, (0.5, 0.4, 0.35), np.radians(30 + j(15))))

    # A board leaning against the -x wall, a picture frame on the +y wall, a lamp under the ceiling.
    lean = np.radians(12)
    bh = 1.6
    x_top = -ROOM_SIZE[0] / 2 + 0.03 + 0.025
    boxes.append(
        _box((x_top + np.sin(lean) * bh / 2, -0.4 + j(0.2), np.cos(lean) * bh / 2), (0.05, 1.0, bh), _rot_y(-lean))
    )
    boxes.append(_box((0.2 + j(0.2), ROOM_SIZE[1] / 2 - 0.03, 1.65), (1.0, 0.04, 0.7)))
    boxes.append(_box((0.0, 0.0, ROOM_SIZE[2] - 0.15), (0.5, 0.5, 0.1)))
    return boxes


class _SceneBuilder:
    """Accumulates faces (two triangles each) and their materials."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.rows: list[dict[str, np.ndarray | float | int]] = []
        self._next_pattern: list[int] = []

    def random_material(self, patterns: tuple[str, ...] | None = None) -> dict[str, np.ndarray | float | int]:
        """Pattern, colours, period and orientation of one material (shared by a box's faces)."""
        rng = self.rng
        if patterns is None:
            if not self._next_pattern:
                self._next_pattern = list(rng.permutation(len(PATTERNS)))
            pattern = int(self._next_pattern.pop())
        else:
            pattern = PATTERNS.index(str(rng.choice(patterns)))
        hue = rng.uniform()
        hue_b = (hue + rng.uniform(0.1, 0.5)) % 1.0
        color_a = np.array(colorsys.hsv_to_rgb(hue, rng.uniform(0.3, 0.9), rng.uniform(0.12, 0.4)))
        color_b = np.array(colorsys.hsv_to_rgb(hue_b, rng.uniform(0.15, 0.7), rng.uniform(0.65, 0.95)))
        period_range = {
            "checker": (0.12, 0.4),
            "stripes": (0.06, 0.2),
            "bricks": (0.22, 0.45),
            "dots": (0.08, 0.22),
            "blobs": (0.2, 0.5),
            "marble": (0.25, 0.6),
        }[PATTERNS[pattern]]
        tint = rng.normal(size=3)
        return {
            "pattern": pattern,
            "color_a": color_a,
            "color_b": color_b,
            "period": float(rng.uniform(*period_range)),
            "angle": float(rng.uniform(0, np.pi)),
            "tint": tint / np.linalg.norm(tint),
        }

    def add_face(
        self, origin: np.ndarray, eu: np.ndarray, ev: np.ndarray, lu: float, lv: float, material: dict
    ) -> None:
        """A rectangle ``origin + a*eu + b*ev``, a in [0, lu], b in [0, lv]; its normal is eu x ev."""
        self.rows.append(
            {
                "origin": origin,
                "axis_u": eu,
                "axis_v": ev,
                "normal": np.cross(eu, ev),
                "lu": lu,
                "lv": lv,
                "seed": int(self.rng.integers(1, 2**32 - 1)),
                **material,
            }
        )

    def add_box(self, box: _Box, material: dict, inward: bool = False) -> None:
        """The six (or five, without the bottom) faces of a box, normals outward (inward for the room)."""
        h = box.size / 2
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            for s in (-1.0, 1.0):
                if k == 2 and s < 0 and not box.bottom:
                    continue
                # R[:, i] x R[:, j] = R[:, k]: keep (i, j) where the wanted normal is +R[:, k].
                a, b = (i, j) if (s > 0) != inward else (j, i)
                eu, ev = box.R[:, a], box.R[:, b]
                origin = box.center + s * h[k] * box.R[:, k] - h[a] * eu - h[b] * ev
                self.add_face(origin, eu, ev, 2 * h[a], 2 * h[b], material)

    def add_room(self) -> None:
        """Floor, ceiling and four walls, each with its own material, normals into the room."""
        sx, sy, sz = ROOM_SIZE
        room = _box((0, 0, sz / 2), (sx, sy, sz))
        floor = self.random_material(("checker", "bricks", "marble"))
        ceiling = self.random_material(("blobs", "dots", "marble"))
        walls = [self.random_material() for _ in range(4)]
        start = len(self.rows)
        self.add_box(room, floor, inward=True)
        for n, row in enumerate(self.rows[start:]):
            normal = np.asarray(row["normal"])
            if normal[2] > 0.5:
                material = floor
            elif normal[2] < -0.5:
                material = ceiling
            else:
                material = walls[n % 4]
            row.update(material)

    def build(self, seed: int) -> SyntheticScene:
        rows = self.rows
        origin = np.array([r["origin"] for r in rows])
        eu = np.array([r["axis_u"] for r in rows])
        ev = np.array([r["axis_v"] for r in rows])
        lu = np.array([r["lu"] for r in rows])[:, None]
        lv = np.array([r["lv"] for r in rows])[:, None]
        corners = np.stack([origin, origin + lu * eu, origin + lu * eu + lv * ev, origin + lv * ev], axis=1)
        vertices = corners.reshape(-1, 3)
        base = 4 * np.arange(len(rows))[:, None]
        triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], axis=1).reshape(-1, 3)
        faces = FaceTable(
            origin=origin,
            axis_u=eu,
            axis_v=ev,
            normal=np.array([r["normal"] for r in rows]),
            pattern=np.array([r["pattern"] for r in rows], dtype=np.int64),
            color_a=np.array([r["color_a"] for r in rows]),
            color_b=np.array([r["color_b"] for r in rows]),
            period=np.array([r["period"] for r in rows]),
            angle=np.array([r["angle"] for r in rows]),
            tint=np.array([r["tint"] for r in rows]),
            seed=np.array([r["seed"] for r in rows], dtype=np.uint32),
        )
        return SyntheticScene(
            vertices=vertices,
            triangles=triangles.astype(np.int64),
            triangle_face=np.repeat(np.arange(len(rows)), 2),
            faces=faces,
            seed=seed,
        )


def _to_o3d_mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32))
    return mesh


# --------------------------------------------------------------------------------------------------------------
# Procedural textures


_HASH_X, _HASH_Y = np.uint32(0x27D4EB2D), np.uint32(0x165667B1)
_MIX_1, _MIX_2 = np.uint32(0x2C1B3C6D), np.uint32(0x297A2D39)


def _lattice(a: np.ndarray) -> np.ndarray:
    """Integer lattice index (as uint32 bits) of the cell holding each coordinate of a (N,)."""
    return np.floor(a).astype(np.int32).view(np.uint32)


def _finish_hash(h: np.ndarray) -> np.ndarray:
    """Avalanche uint32 h (N,) in place; returns float32 values in [0, 1)."""
    h ^= h >> np.uint32(15)
    h *= _MIX_1
    h ^= h >> np.uint32(12)
    h *= _MIX_2
    h ^= h >> np.uint32(15)
    return h.astype(np.float32) * np.float32(2.0**-32)


def _hash(x: np.ndarray, y: np.ndarray, seed: np.ndarray | np.uint32) -> np.ndarray:
    """Deterministic uniform float32 values in [0, 1) of the lattice cells holding (x, y) (N,), per seed."""
    with np.errstate(over="ignore"):
        h = _lattice(x) * _HASH_X
        h ^= _lattice(y) * _HASH_Y
        h ^= seed
        return _finish_hash(h)


def _offset_seed(seed: np.ndarray, k: int) -> np.ndarray:
    return seed ^ np.uint32((k * 0x9E3779B9) & 0xFFFFFFFF)


def value_noise(x: np.ndarray, y: np.ndarray, seed: np.ndarray | np.uint32) -> np.ndarray:
    """Smooth value noise in [-1, 1] (float32) with unit lattice spacing; x, y (N,) float, seed uint32."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    sx = tx * tx * (3 - 2 * tx)
    sy = ty * ty * (3 - 2 * ty)
    with np.errstate(over="ignore"):
        hx0 = fx.astype(np.int32).view(np.uint32) * _HASH_X
        hx1 = hx0 + _HASH_X
        hy0 = fy.astype(np.int32).view(np.uint32) * _HASH_Y
        hy1 = hy0 + _HASH_Y
        hy0 ^= seed
        hy1 ^= seed
        h00, h10 = _finish_hash(hx0 ^ hy0), _finish_hash(hx1 ^ hy0)
        h01, h11 = _finish_hash(hx0 ^ hy1), _finish_hash(hx1 ^ hy1)
    h10 -= h00
    h10 *= sx
    h00 += h10  # row y0
    h11 -= h01
    h11 *= sx
    h01 += h11  # row y1
    h01 -= h00
    h01 *= sy
    h00 += h01
    h00 *= 2
    h00 -= 1
    return h00


def fbm(
    x: np.ndarray,
    y: np.ndarray,
    seed: np.ndarray,
    wavelengths: np.ndarray,
    persistence: float,
    footprint: np.ndarray,
) -> np.ndarray:
    """Multi-octave value noise, roughly in [-1, 1] (float32), with octaves finer than ~2 pixels faded out.

    x, y, footprint: (N,) in the same length unit as ``wavelengths`` (decreasing); seed (N,) uint32.
    An octave's weight is 1 where its wavelength spans >= 4 pixels, fading to 0 at 2 pixels.
    """
    total = np.zeros(len(x), dtype=np.float32)
    half_inv_fp = (0.5 / np.maximum(footprint, 1e-9)).astype(np.float32)
    norm = 0.0
    for k, lam in enumerate(wavelengths):
        amp = persistence**k
        norm += amp
        weight = np.clip(np.float32(lam) * half_inv_fp - 1, 0, 1)
        weight *= np.float32(amp)
        idx = np.flatnonzero(weight)
        if len(idx) == 0:
            continue
        inv = 1.0 / lam
        if 2 * len(idx) > len(x):
            total += weight * value_noise(x * inv, y * inv, _offset_seed(seed, k))
        else:
            total[idx] += weight[idx] * value_noise(x[idx] * inv, y[idx] * inv, _offset_seed(seed[idx], k))
    return total / np.float32(norm)


def _aa_step(d: np.ndarray, w: np.ndarray) -> np.ndarray:
    """0 -> 1 across d = 0 over a ramp of width w (both in pattern units): an anti-aliased step."""
    return np.clip(0.5 + d / np.maximum(w, 1e-6), 0.0, 1.0)


def _square(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Anti-aliased square wave of period 1 in [-1, 1]: +1 on [0, 0.5), -1 on [0.5, 1)."""
    d = 0.25 - np.abs(np.mod(x + 0.25, 1.0) - 0.5)  # signed distance to the nearest edge, + inside
    return 2.0 * _aa_step(d, w) - 1.0


def _pattern(kind: str, x: np.ndarray, y: np.ndarray, w: np.ndarray, seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pattern mix t in [0, 1] (0: colour a, 1: colour b) and per-cell variation in [-1, 1].

    x, y: (N,) pattern coordinates (one unit = one period); w: (N,) pixel footprint in pattern units.
    """
    zero = np.zeros_like(x)
    if kind == "checker":
        t = 0.5 + 0.5 * _square(x, w) * _square(y, w)
        return t, 2 * _hash(np.floor(2 * x), np.floor(2 * y), seed) - 1
    if kind == "stripes":
        xw = x + 0.35 * fbm(0.3 * x, 0.3 * y, seed, np.array([1.0, 0.5]), 0.5, 0.3 * w)
        return 0.5 + 0.5 * _square(xw, w), 2 * _hash(np.floor(xw), zero, seed) - 1
    if kind == "bricks":
        row = np.floor(2 * y)
        xs = x + 0.5 * np.mod(row, 2)
        col = np.floor(xs)
        fx, fy = xs - col, 2 * y - row
        d = np.minimum(np.minimum(fx, 1 - fx), 0.5 * np.minimum(fy, 1 - fy)) - 0.035
        return _aa_step(d, w), 2 * _hash(col, row, seed) - 1
    if kind == "dots":
        cx, cy = np.floor(x), np.floor(y)
        h1, h2 = _hash(cx, cy, seed), _hash(cx, cy, _offset_seed(seed, 101))
        r = 0.12 + 0.2 * _hash(cx, cy, _offset_seed(seed, 202))
        px, py = cx + 0.5 + 0.5 * (h1 - 0.5), cy + 0.5 + 0.5 * (h2 - 0.5)
        d = r - np.hypot(x - px, y - py)
        return _aa_step(d, w), 2 * h1 - 1
    if kind == "blobs":
        n = fbm(x, y, seed, np.array([1.0, 0.5, 0.25]), 0.55, w)
        return _aa_step(n, 0.08 + w), zero
    if kind == "marble":
        n = fbm(x, y, seed, np.array([1.0, 0.5, 0.25]), 0.5, w)
        return 0.5 + 0.5 * np.sin(2 * np.pi * (x + 1.8 * n)), zero
    raise ValueError(f"unknown pattern {kind!r}")


def _face_projections(faces: FaceTable) -> tuple[np.ndarray, np.ndarray]:
    """Per-face affine maps from world points to (u, v, x, y): A (M, 4, 3) and b (M, 4).

    u, v: metres along the face axes from its origin; x, y: the same rotated by the pattern angle and
    divided by the pattern period (pattern units).
    """
    c, s = np.cos(faces.angle)[:, None], np.sin(faces.angle)[:, None]
    px = (c * faces.axis_u - s * faces.axis_v) / faces.period[:, None]
    py = (s * faces.axis_u + c * faces.axis_v) / faces.period[:, None]
    A = np.stack([faces.axis_u, faces.axis_v, px, py], axis=1)
    return A, np.einsum("mij,mj->mi", A, faces.origin)


def shade_points(
    faces: FaceTable, face: np.ndarray, points: np.ndarray, footprint: np.ndarray, shading: float = 0.25
) -> np.ndarray:
    """Colours (N, 3) uint8 RGB of world points (N, 3), metres, on faces ``face`` (N,) of the table.

    footprint: (N,) metres per pixel on the surface at each point (controls the anti-aliasing only).
    Texture is a function of the point and its face alone (plus the fixed Lambertian term of the normal).
    """
    A, b = _face_projections(faces)
    coords = (np.einsum("nij,nj->ni", A[face], points) - b[face]).astype(np.float32)
    u, v, x, y = coords.T
    seed = faces.seed[face]
    fp = footprint.astype(np.float32)
    w = fp / faces.period[face].astype(np.float32)

    t = np.zeros(len(face), dtype=np.float32)
    cellvar = np.zeros(len(face), dtype=np.float32)
    kinds = faces.pattern[face]
    for k, kind in enumerate(PATTERNS):
        sel = np.flatnonzero(kinds == k)
        if len(sel):
            t[sel], cellvar[sel] = _pattern(kind, x[sel], y[sel], w[sel], seed[sel])

    color_a = faces.color_a.astype(np.float32)
    color_b = faces.color_b.astype(np.float32)
    rgb = color_a[face] + (color_b - color_a)[face] * t[:, None]
    detail = fbm(u, v, _offset_seed(seed, 7), _DETAIL_WAVELENGTHS, 0.8, fp)  # std about 0.18
    gain = 1 + 0.22 * cellvar
    gain *= 1 + 0.9 * detail
    rgb *= gain[:, None]
    rgb += (0.2 * detail)[:, None]
    tint = fbm(u, v, _offset_seed(seed, 11), np.array([0.8, 0.4]), 0.5, fp)
    rgb += (0.12 * tint)[:, None] * faces.tint.astype(np.float32)[face]
    lambert = (1.0 - shading) + shading * np.abs(faces.normal @ _LIGHT)
    rgb *= (255.0 * lambert).astype(np.float32)[face][:, None]
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------------------
# Camera path and rendering


def camera_path(config: SyntheticConfig) -> np.ndarray:
    """(N, 4, 4) float64 ``T_world_cam`` poses of the configured loop (camera-to-world, OpenCV axes)."""
    phase = np.radians(config.start_phase_deg + config.deg_per_frame * np.arange(config.n_frames))
    return np.stack([_pose_at(config, float(p)) for p in phase])


def _pose_at(config: SyntheticConfig, phi: float) -> np.ndarray:
    """Pose at loop phase ``phi`` (radians); every term is 2 pi periodic in phi."""
    rx, ry = config.path_radii
    position = np.array(
        [rx * np.cos(phi), ry * np.sin(phi), config.camera_height + config.height_amplitude * np.sin(2 * phi + 0.4)]
    )
    jitter = config.look_jitter * np.array([np.cos(2 * phi + 1.0), np.sin(phi + 2.0), 0.3 * np.sin(3 * phi)])
    target = np.asarray(config.look_target, dtype=np.float64) + jitter
    forward = target - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward], axis=1)
    roll = np.radians(config.roll_amplitude_deg) * np.sin(2 * phi + 0.7)
    c, s = np.cos(roll), np.sin(roll)
    R = R @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_pose(R, position)


def _add_depth_noise(depth: np.ndarray, config: SyntheticConfig, frame: int) -> np.ndarray:
    """Depth (H, W) float32 with the configured noise (std ``depth_noise_std`` * z^2) and range cut-off."""
    out = depth.copy()
    valid = out > 0
    if config.depth_noise_std > 0:
        rng = np.random.default_rng([config.seed, 0xD3, frame])
        z = out[valid].astype(np.float64)
        out[valid] = np.maximum(z + rng.normal(size=z.shape) * config.depth_noise_std * z * z, 1e-3)
    if config.max_depth is not None:
        out[out > config.max_depth] = 0.0
    return out


def render_sequence(config: SyntheticConfig | None = None, scene: SyntheticScene | None = None) -> SyntheticSequence:
    """Render the configured sequence (``scene`` defaults to ``make_scene(config.seed)``).

    Returns colours, depths along z (noise and range cut-off applied as configured), ground-truth
    ``T_world_cam`` poses, timestamps at ``config.fps`` and the reference surface.
    """
    config = SyntheticConfig() if config is None else config
    scene = make_scene(config.seed) if scene is None else scene
    intrinsics = config.camera
    poses = camera_path(config)
    n, h, w = config.n_frames, intrinsics.height, intrinsics.width
    colors = np.empty((n, h, w, 3), dtype=np.uint8)
    depths = np.empty((n, h, w), dtype=np.float32)
    start = time.perf_counter()
    for i, pose in enumerate(poses):
        colors[i], depth = scene.render(pose, intrinsics, shading=config.shading)
        depths[i] = _add_depth_noise(depth, config, i)
    logger.debug("rendered %d synthetic frames at %dx%d in %.2f s", n, w, h, time.perf_counter() - start)
    return SyntheticSequence(
        colors=colors,
        depths=depths,
        poses=poses,
        timestamps=np.arange(n, dtype=np.float64) / config.fps,
        intrinsics=intrinsics,
        surface_vertices=scene.vertices.copy(),
        surface_triangles=scene.triangles.copy(),
        config=config,
    )


def sample_surface(
    mesh: o3d.t.geometry.TriangleMesh | tuple[np.ndarray, np.ndarray], n: int, seed: int = 0
) -> np.ndarray:
    """(n, 3) float64 points drawn uniformly by area from a triangle mesh (an Open3D tensor mesh or a
    (vertices (V, 3), triangles (F, 3)) pair), deterministic in ``seed``. Units and frame are the mesh's.
    """
    if isinstance(mesh, tuple):
        vertices, triangles = (np.asarray(a) for a in mesh)
    else:
        vertices, triangles = mesh.vertex.positions.numpy(), mesh.triangle.indices.numpy()
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles, dtype=np.int64)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if n <= 0 or area.sum() <= 0:
        return np.zeros((max(n, 0), 3))
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.uniform(size=n)), rng.uniform(size=n)
    a, b, c = tri[pick, 0], tri[pick, 1], tri[pick, 2]
    return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


def write_synthetic(folder: str | Path, config: SyntheticConfig | None = None) -> Path:
    """Render ``config`` and write it as a TUM-layout sequence in ``folder`` (with ground truth), plus the
    reference surface ``surface.ply`` (world frame, metres) beside it. Returns ``folder``.

    All writing goes through ``recon.io`` (``tum.write_sequence``, ``mesh.write_mesh``; both atomic).
    """
    from recon.io.mesh import write_mesh
    from recon.io.tum import write_sequence

    folder = Path(folder)
    sequence = render_sequence(config)
    write_sequence(folder, sequence.colors, sequence.depths, sequence.timestamps, sequence.intrinsics, sequence.poses)
    write_mesh(folder / "surface.ply", sequence.surface_vertices, sequence.surface_triangles)
    return folder
