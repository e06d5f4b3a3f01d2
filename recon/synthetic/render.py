"""A synthetic RGB-D sequence: its settings, the looping camera path, depth noise, rendering (moving objects
included), surface samples.

Cameras follow the ``recon.types`` conventions: poses are ``T_world_cam`` (camera-to-world, world frame of
``recon.synthetic.scene``), OpenCV axes (x right, y down, z forward). Depth is the z coordinate in the camera
frame (not the ray length), float32 metres, 0 invalid.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from recon.errors import ConfigError
from recon.geometry import backproject, make_pose, transform_points
from recon.synthetic.moving import make_moving_objects, path_fits
from recon.synthetic.scene import ROOM_SIZE, SyntheticScene, make_scene, to_o3d_mesh
from recon.types import Intrinsics, Sequence, Trajectory

logger = logging.getLogger(__name__)

DEFAULT_INTRINSICS = Intrinsics(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
"""The Kinect-like default camera at 640 x 480; other image sizes use it scaled."""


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
    textures, the furniture's small random placement and size changes, the moving objects, and the depth noise.

    ``pan_deg_per_frame`` (0: off) turns the view direction about the world vertical by that many more degrees
    every frame, a camera panning quickly while it walks the loop (the path then closes only where the pan
    over ``frames_per_loop`` frames is a whole number of turns). ``moving_objects`` (0: none) people and boxes
    cross the view, walking around the room's far side (``recon.synthetic.moving``); they are rendered into
    colour and depth, never into the reference surface, which stays the static room.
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
    pan_deg_per_frame: float = 0.0
    moving_objects: int = 0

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
        if self.moving_objects < 0:
            raise ConfigError(f"synthetic moving_objects must be >= 0, got {self.moving_objects}")
        if self.moving_objects and not path_fits(self.path_radii):
            raise ConfigError(f"synthetic path_radii {self.path_radii} leave no room for moving objects around them")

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
    surface_triangles: (F, 3) int64 of the scene's reference surface (every face, seen or not; the static
    room only). moving_masks: (N, H, W) bool, the pixels showing a moving object, and object_poses: (K, N, 4, 4)
    float64 ``T_world_obj`` of the K moving objects; both None without moving objects.
    """

    colors: np.ndarray
    depths: np.ndarray
    poses: np.ndarray
    timestamps: np.ndarray
    intrinsics: Intrinsics
    surface_vertices: np.ndarray
    surface_triangles: np.ndarray
    config: SyntheticConfig = field(default_factory=SyntheticConfig)
    moving_masks: np.ndarray | None = None
    object_poses: np.ndarray | None = None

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
        return to_o3d_mesh(self.surface_vertices, self.surface_triangles)

    def observed_points(self, stride: int = 4) -> np.ndarray:
        """(M, 3) world points, metres, of every ``stride``-th valid depth pixel of every frame (pixels showing a
        moving object left out).

        The part of the reference surface the camera actually saw, e.g. for completeness metrics.
        """
        chunks = []
        for k, (depth, pose) in enumerate(zip(self.depths, self.poses, strict=True)):
            if self.moving_masks is not None:
                depth = np.where(self.moving_masks[k], 0.0, depth).astype(depth.dtype)
            points, _ = backproject(depth, self.intrinsics, stride=stride)
            chunks.append(transform_points(pose, points))
        return np.concatenate(chunks) if chunks else np.zeros((0, 3))


# --------------------------------------------------------------------------------------------------------------
# Camera path and rendering


def camera_path(config: SyntheticConfig) -> np.ndarray:
    """(N, 4, 4) float64 ``T_world_cam`` poses of the configured loop (camera-to-world, OpenCV axes)."""
    pan = np.radians(config.pan_deg_per_frame * np.arange(config.n_frames))
    return np.stack([_pose_at(config, float(p), float(a)) for p, a in zip(_phase(config), pan, strict=True)])


def _phase(config: SyntheticConfig) -> np.ndarray:
    """(N,) loop phase of every frame, radians."""
    return np.radians(config.start_phase_deg + config.deg_per_frame * np.arange(config.n_frames))


def _pose_at(config: SyntheticConfig, phi: float, pan: float = 0.0) -> np.ndarray:
    """Pose at loop phase ``phi`` (radians), the view turned by ``pan`` radians about the world vertical; every
    term but the pan is 2 pi periodic in phi."""
    rx, ry = config.path_radii
    position = np.array(
        [rx * np.cos(phi), ry * np.sin(phi), config.camera_height + config.height_amplitude * np.sin(2 * phi + 0.4)]
    )
    jitter = config.look_jitter * np.array([np.cos(2 * phi + 1.0), np.sin(phi + 2.0), 0.3 * np.sin(3 * phi)])
    target = np.asarray(config.look_target, dtype=np.float64) + jitter
    forward = target - position
    if pan:
        c, s = np.cos(pan), np.sin(pan)
        forward = np.array([c * forward[0] - s * forward[1], s * forward[0] + c * forward[1], forward[2]])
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
    ``T_world_cam`` poses, timestamps at ``config.fps``, the reference surface (the static room) and, with moving
    objects, their poses and the pixels showing them. A frame with moving objects is cast against one scene of
    the static room plus the objects at that frame's poses, so the nearest surface wins every pixel.
    """
    config = SyntheticConfig() if config is None else config
    scene = make_scene(config.seed) if scene is None else scene
    intrinsics = config.camera
    poses = camera_path(config)
    movers = make_moving_objects(config.moving_objects, config.seed, _phase(config), config.path_radii, config.fps)
    n, h, w = config.n_frames, intrinsics.height, intrinsics.width
    colors = np.empty((n, h, w, 3), dtype=np.uint8)
    depths = np.empty((n, h, w), dtype=np.float32)
    masks = np.zeros((n, h, w), dtype=bool) if movers else None
    start = time.perf_counter()
    for i, pose in enumerate(poses):
        if movers:
            frame_scene = scene.combined([m.at(i) for m in movers])
            colors[i], depth, triangle = frame_scene.render_hits(pose, intrinsics, shading=config.shading)
            masks[i] = triangle >= len(scene.triangles)
        else:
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
        moving_masks=masks,
        object_poses=np.stack([m.poses for m in movers]) if movers else None,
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
    reference surface ``surface.ply`` (world frame, metres; the static room, without moving objects) beside it.
    Returns ``folder``.

    All writing goes through ``recon.io`` (``tum.write_sequence``, ``mesh.write_mesh``; both atomic).
    """
    from recon.io.formats.mesh import write_mesh
    from recon.io.readers.tum import write_sequence

    folder = Path(folder)
    sequence = render_sequence(config)
    write_sequence(folder, sequence.colors, sequence.depths, sequence.timestamps, sequence.intrinsics, sequence.poses)
    write_mesh(folder / "surface.ply", sequence.surface_vertices, sequence.surface_triangles)
    return folder
