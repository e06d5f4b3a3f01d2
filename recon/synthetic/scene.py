"""The synthetic room: boxes, furniture, the scene builder and its face table, and one-view ray casting.

The scene is a closed room (floor, ceiling, four walls; 6 x 5 x 3 m by default) with furniture made of boxes (a
table with legs and objects on it, a shelf unit with items, a cabinet, stacked and rotated cubes, a leaning
board, a picture frame, a ceiling lamp); each box's faces share one material (``recon.synthetic.texture``).

World frame: metres, z up, floor at z = 0, room centred on the origin in x and y.

A scene can be moved rigidly (``SyntheticScene.moved``: a moving object) and combined with others into one
scene (``SyntheticScene.combined``), which is how a frame with moving objects is cast with correct occlusion.

Rendering uses Open3D's ``RaycastingScene``. Open3D puts pixel centres at ``u + 0.5``; ``recon`` puts them at
integer ``u`` (see ``recon.geometry.pixel_grid``), so the principal point is shifted by half a pixel when the
rays are made.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field, fields, replace

import numpy as np
import open3d as o3d

from recon.geometry import invert_pose
from recon.synthetic.texture import PATTERNS, FaceTable, shade_points
from recon.types import Intrinsics

ROOM_SIZE = (6.0, 5.0, 3.0)
"""Room extent in metres along world x, y, z: x in [-3, 3], y in [-2.5, 2.5], z in [0, 3]."""

_MISS = np.uint32(0xFFFFFFFF)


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
        return to_o3d_mesh(self.vertices, self.triangles)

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
        color, depth, _ = self.render_hits(T_world_cam, intrinsics, shading)
        return color, depth

    def render_hits(
        self, T_world_cam: np.ndarray, intrinsics: Intrinsics, shading: float = 0.25
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``render``'s colour and depth, plus the triangle (row of ``triangles``) each pixel sees: (H, W) int64,
        -1 where no triangle was hit."""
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
        triangle = np.full(h * w, -1, dtype=np.int64)
        triangle[hit] = prim[hit].astype(np.int64)
        return color.reshape(h, w, 3), depth.reshape(h, w), triangle.reshape(h, w)

    def moved(self, T_world_obj: np.ndarray) -> SyntheticScene:
        """This scene's geometry and texture frames moved rigidly by ``T_world_obj`` (4, 4), so that its
        vertices, given in an object frame, are in the world frame; a surface point keeps its colour."""
        R, t = T_world_obj[:3, :3], T_world_obj[:3, 3]
        f = self.faces
        faces = replace(
            f, origin=f.origin @ R.T + t, axis_u=f.axis_u @ R.T, axis_v=f.axis_v @ R.T, normal=f.normal @ R.T
        )
        return SyntheticScene(self.vertices @ R.T + t, self.triangles, self.triangle_face, faces, self.seed)

    def combined(self, others: list[SyntheticScene]) -> SyntheticScene:
        """One scene holding this one's triangles first (same rows) and then each of ``others``' (same frame)."""
        scenes = [self, *others]
        vertex_start = np.cumsum([0] + [len(s.vertices) for s in scenes[:-1]])
        face_start = np.cumsum([0] + [len(s.faces.origin) for s in scenes[:-1]])
        tables = [s.faces for s in scenes]
        faces = FaceTable(**{k.name: np.concatenate([getattr(t, k.name) for t in tables]) for k in fields(FaceTable)})
        return SyntheticScene(
            vertices=np.concatenate([s.vertices for s in scenes]),
            triangles=np.concatenate([s.triangles + v0 for s, v0 in zip(scenes, vertex_start, strict=True)]),
            triangle_face=np.concatenate([s.triangle_face + f0 for s, f0 in zip(scenes, face_start, strict=True)]),
            faces=faces,
            seed=self.seed,
        )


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


def make_box_object(
    parts: list[tuple[np.ndarray, np.ndarray, float]], material_of: list[int], seed: int
) -> SyntheticScene:
    """A scene of boxes alone (no room), e.g. a moving object in its own frame (metres, z up).

    parts: (centre (3,), full size (3,), yaw about z in radians) per box; material_of: per part, which of the
    object's materials it wears (parts with the same number share one). Materials and texture seeds are drawn
    from ``seed``.
    """
    rng = np.random.default_rng([seed, 0x0B1EC7])
    builder = _SceneBuilder(rng)
    materials = {m: builder.random_material() for m in sorted(set(material_of))}
    for (center, size, yaw), m in zip(parts, material_of, strict=True):
        builder.add_box(_Box(np.asarray(center, float), np.asarray(size, float), _rot_z(yaw)), materials[m])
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


def to_o3d_mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    """An Open3D tensor mesh of vertices (V, 3) and triangles (F, 3), float32 / int32, in their frame and unit."""
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32))
    return mesh
