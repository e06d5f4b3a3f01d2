"""A TSDF volume (Open3D ``VoxelBlockGrid``): integrate RGB-D frames at known poses, ray cast, extract a mesh.

Shared by the fuse stage (the final mesh) and the register stage (frame-to-model tracking). Poses are
``T_world_cam`` (camera-to-world, metres); Open3D wants the extrinsic world-to-camera, ``inv(T_world_cam)``.

Open3D details this module relies on (open3d 0.20, checked in its integration kernel):

- Depth is float32 metres with ``depth_scale=1.0`` (Open3D divides by the scale), which then requires the
  colour as float32 in [0, 1]; the other accepted pair is uint16 depth with uint8 colour. Colour is stored
  scaled to [0, 255] and comes back in [0, 1] from ``extract_triangle_mesh`` and ``ray_cast``.
- Integration projects a voxel to the pixel ``int(u)`` (truncation), i.e. its pixel centres are at ``u + 0.5``.
  recon puts pixel centres at integer ``u`` (``recon.geometry.pixel_grid``), so the principal point is
  shifted by half a pixel in the intrinsic matrix handed to integration. The ray cast shoots its rays
  through integer pixel coordinates, recon's centres, so it gets the camera matrix unchanged.
- The ray cast finds the surface from nearest-voxel TSDF values, so its depth is off by up to a voxel (a median
  4.6 mm too near at 1 cm voxels on the synthetic room, where the extracted mesh is exact to 0.2 mm). Moving
  each hit onto the trilinear zero crossing (a secant step) fixed that there, but frame-to-model tracking on
  RedKitchen came out worse with it (ATE 3.60 vs 3.29 cm; trajectory 3.6% too long), so the cast is left as is.
- The legacy ``ScalableTSDFVolume`` integrates nothing in open3d 0.20 (an empty mesh, silently); it is not used.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from recon.geometry import invert_pose
from recon.types import Intrinsics, Mesh

__all__ = ["TsdfVolume"]

_TILE = 8
"""Open3D's ray cast works on tiles of this many pixels a side (``TsdfVolume._cast``)."""
_RECASTS = 2
"""``TsdfVolume.ray_cast``: at most this many repeats of a cast that came out with holes."""


class TsdfVolume:
    """A TSDF in the world frame, coloured unless ``color`` is False.

    voxel_size: metres. trunc_voxel_multiplier: the truncation distance in voxels. depth_min / depth_max:
    metres; depth outside is ignored when integrating (and bounds the rays when ray casting). Without colour
    the volume stores and casts depth only (for frame-to-model tracking by geometry alone: 30% cheaper to
    integrate and to cast at 320 x 240, 1 cm voxels, here).
    """

    def __init__(
        self,
        voxel_size: float,
        trunc_voxel_multiplier: float,
        depth_min: float,
        depth_max: float,
        block_resolution: int = 8,
        block_count: int = 20000,
        device: str = "CPU:0",
        color: bool = True,
    ) -> None:
        self.device = o3c.Device(device)
        self.color = bool(color)
        self.voxel_size = float(voxel_size)
        self.trunc = float(trunc_voxel_multiplier)  # pybind rejects ints
        self.depth_min, self.depth_max = float(depth_min), float(depth_max)
        attributes = (("tsdf", 1), ("weight", 1), ("color", 3)) if self.color else (("tsdf", 1), ("weight", 1))
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=tuple(name for name, _ in attributes),
            attr_dtypes=tuple(o3c.float32 for _ in attributes),
            attr_channels=tuple(channels for _, channels in attributes),
            voxel_size=self.voxel_size,
            block_resolution=int(block_resolution),
            block_count=int(block_count),
            device=self.device,
        )
        self.frames_integrated = 0

    @property
    def blocks(self) -> int:
        """Voxel blocks allocated."""
        return int(self.grid.hashmap().size())

    def integrate(self, color: np.ndarray, depth: np.ndarray, T_world_cam: np.ndarray, intrinsics: Intrinsics) -> bool:
        """Integrate one frame: color (H, W, 3) uint8 RGB (unused without colour), depth (H, W) float32 metres
        (0 invalid).

        Returns False (and integrates nothing) when the frame has no valid depth in [depth_min, depth_max].
        """
        depth_image = self._depth_image(depth)
        if depth_image is None:
            return False  # Open3D raises on a frame that touches no block
        K, extrinsic = _open3d_intrinsic(intrinsics), _extrinsic(T_world_cam)
        blocks = self._touched(depth_image, K, extrinsic)
        if self.color:
            color01 = np.ascontiguousarray(color, dtype=np.float32) * np.float32(1.0 / 255.0)
            color_image = o3d.t.geometry.Image(o3c.Tensor.from_numpy(color01).to(self.device))
            self.grid.integrate(blocks, depth_image, color_image, K, K, extrinsic, 1.0, self.depth_max, self.trunc)
        else:
            self.grid.integrate(blocks, depth_image, K, extrinsic, 1.0, self.depth_max, self.trunc)
        self.frames_integrated += 1
        return True

    def blocks_touched(self, depth: np.ndarray, T_world_cam: np.ndarray, intrinsics: Intrinsics) -> int:
        """Voxel blocks that integrating depth (H, W) float32 metres at ``T_world_cam`` would touch (none is
        allocated): what a volume for that frame alone needs of ``block_count``."""
        depth_image = self._depth_image(depth)
        if depth_image is None:
            return 0
        return int(self._touched(depth_image, _open3d_intrinsic(intrinsics), _extrinsic(T_world_cam)).shape[0])

    def _touched(self, depth_image: o3d.t.geometry.Image, K: o3c.Tensor, extrinsic: o3c.Tensor) -> o3c.Tensor:
        """(M, 3) coordinates of the blocks within the truncation band of ``depth_image``'s points."""
        return self.grid.compute_unique_block_coordinates(depth_image, K, extrinsic, 1.0, self.depth_max, self.trunc)

    def ray_cast(
        self, T_world_cam: np.ndarray, intrinsics: Intrinsics, frustum_depth: np.ndarray, weight_threshold: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(colour (h, w, 3) uint8 (zeros without colour), depth (h, w) float32 metres, 0 where no surface) seen
        from ``T_world_cam``.

        The image has ``intrinsics``' size. frustum_depth: a depth image (any size, float32 metres) whose
        blocks under ``T_world_cam`` bound the rays (usually the frame about to be tracked); voxels observed
        with a weight below ``weight_threshold`` are not a surface.
        """
        h, w = intrinsics.height, intrinsics.width
        empty = (np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32))
        depth_image = self._depth_image(frustum_depth)
        if depth_image is None or self.blocks == 0:
            return empty
        fh, fw = frustum_depth.shape
        K_frustum = o3c.Tensor(intrinsics.scaled(fw, fh).K, o3c.float64)
        extrinsic = _extrinsic(T_world_cam)
        blocks = self._touched(depth_image, K_frustum, extrinsic)
        K = o3c.Tensor(intrinsics.K, o3c.float64)
        depth, color = self._cast(blocks, K, extrinsic, w, h, weight_threshold)
        expected = 0.9 * np.count_nonzero(depth_image.as_tensor().numpy()) * (w * h) / (fw * fh)
        for _ in range(_RECASTS):
            # Open3D sizes its ray-range buffer on the fly: a cast that needed more than it had comes out with
            # holes (and grows the buffer to what it needed), so a cast that sees much less than the frame is
            # repeated while that gains.
            if np.count_nonzero(depth) >= expected:
                break
            again, again_color = self._cast(blocks, K, extrinsic, w, h, weight_threshold)
            if np.count_nonzero(again) <= np.count_nonzero(depth):
                break
            depth, color = again, again_color
        color[depth == 0] = 0
        return color, depth

    def _cast(
        self, blocks: o3c.Tensor, K: o3c.Tensor, extrinsic: o3c.Tensor, w: int, h: int, weight_threshold: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(depth (h, w) float32 metres, 0 where no surface, colour (h, w, 3) uint8) of Open3D's ray cast.

        Open3D estimates each ray's range on tiles of 8 x 8 pixels and never returns from a cast whose width or
        height is not a multiple of 8 (open3d 0.20: 240 x 180 hangs on its first cast), so the image is cast
        padded to whole tiles and cropped: the padding only adds rays beyond the image's edges.
        """
        w_cast, h_cast = -(-w // _TILE) * _TILE, -(-h // _TILE) * _TILE
        result = self.grid.ray_cast(
            block_coords=blocks,
            intrinsic=K,
            extrinsic=extrinsic,
            width=w_cast,
            height=h_cast,
            render_attributes=["depth", "color"] if self.color else ["depth"],
            depth_scale=1.0,
            depth_min=self.depth_min,
            depth_max=self.depth_max,
            weight_threshold=float(weight_threshold),
            trunc_voxel_multiplier=self.trunc,
        )
        depth = result["depth"].cpu().numpy().reshape(h_cast, w_cast)[:h, :w].astype(np.float32)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
        if not self.color:
            return depth, np.zeros((h, w, 3), np.uint8)
        color = result["color"].cpu().numpy().reshape(h_cast, w_cast, 3)[:h, :w]
        color = np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return depth, color

    def extract_mesh(self, weight_threshold: float) -> Mesh:
        """The zero level set as a coloured mesh (world frame, metres; colours in [0, 1]); ``Mesh.empty()`` when
        no voxel reaches ``weight_threshold``."""
        if self.blocks == 0:
            return Mesh.empty()
        mesh = self.grid.extract_triangle_mesh(weight_threshold=float(weight_threshold)).cpu()
        if "positions" not in mesh.vertex or mesh.vertex.positions.shape[0] == 0 or "indices" not in mesh.triangle:
            return Mesh.empty()
        vertices = mesh.vertex.positions.numpy().astype(np.float64)
        triangles = mesh.triangle.indices.numpy().astype(np.int64)
        if self.color and "colors" in mesh.vertex:
            colors = np.clip(mesh.vertex.colors.numpy().astype(np.float64), 0.0, 1.0)
        else:
            colors = np.zeros_like(vertices)
        return Mesh(vertices, triangles, colors)

    def _depth_image(self, depth: np.ndarray) -> o3d.t.geometry.Image | None:
        """Depth limited to [depth_min, depth_max] as an Open3D image; None when no pixel is left."""
        depth = np.asarray(depth, dtype=np.float32)
        depth = np.where((depth >= self.depth_min) & (depth <= self.depth_max), depth, np.float32(0.0))
        if not np.any(depth > 0):
            return None
        return o3d.t.geometry.Image(o3c.Tensor.from_numpy(np.ascontiguousarray(depth)).to(self.device))


def _open3d_intrinsic(intrinsics: Intrinsics) -> o3c.Tensor:
    """(3, 3) float64 camera matrix for Open3D's integration: principal point shifted by +0.5 px (its pixel
    centres are at u + 0.5)."""
    K = intrinsics.K.copy()
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    return o3c.Tensor(K, o3c.float64)


def _extrinsic(T_world_cam: np.ndarray) -> o3c.Tensor:
    """Open3D's extrinsic (world-to-camera) of a camera-to-world pose."""
    return o3c.Tensor(invert_pose(np.asarray(T_world_cam, dtype=np.float64)), o3c.float64)
