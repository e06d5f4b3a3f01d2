"""TSDF fusion on a synthetic sequence with exact poses, fragment removal, and the mesh metrics."""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import pytest

from recon.config import FuseConfig
from recon.evaluate import mesh_accuracy_completeness
from recon.framecache import FrameCache
from recon.geometry import backproject, invert_pose, project, transform_points
from recon.stages import fuse
from recon.stages.fuse import HeldFrames, fuse_frames, fuse_main_segment, fusion_frame, remove_small_fragments
from recon.synthetic import SyntheticConfig, SyntheticSequence, render_sequence
from recon.types import Frame, Mesh

VOXEL = 0.02
DEPTH_MAX = 5.0
CONFIG = FuseConfig(voxel_size=VOXEL, depth_max=DEPTH_MAX, trunc_voxel_multiplier=4.0, block_count=4000)
"""2 cm voxels, an 8 cm truncation band (the default band at the default 1 cm voxels)."""


@pytest.fixture(scope="module")
def sequence() -> SyntheticSequence:
    """30 frames at 320 x 240 over 60 degrees of the synthetic loop (exact poses and depth)."""
    return render_sequence(SyntheticConfig(n_frames=30, width=320, height=240, deg_per_frame=2.0))


@pytest.fixture(scope="module")
def mesh(sequence: SyntheticSequence) -> Mesh:
    return fuse_frames(zip(sequence.colors, sequence.depths, strict=True), sequence.poses, sequence.intrinsics, CONFIG)


def test_three_frames_still_give_a_mesh(sequence: SyntheticSequence) -> None:
    """weight_threshold 3 over 3 frames would keep only what all three see; half of them must do instead."""
    picks = [0, 10, 20]
    frames = [(sequence.colors[k], sequence.depths[k]) for k in picks]
    mesh = fuse_frames(frames, sequence.poses[picks], sequence.intrinsics, CONFIG)
    assert len(mesh.triangles) > 1000
    assert np.median(surface_distance(sequence, mesh.vertices)) < VOXEL / 2


def surface_distance(sequence: SyntheticSequence, points: np.ndarray) -> np.ndarray:
    """(N,) exact distance, metres, from world points to the synthetic scene's surface."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(sequence.surface_mesh())
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().astype(np.float64)


def observed_points(sequence: SyntheticSequence, depth_max: float, stride: int = 2) -> np.ndarray:
    """(M, 3) world points of the valid depth pixels up to ``depth_max`` metres (what fusion could see)."""
    chunks = []
    for depth, pose in zip(sequence.depths, sequence.poses, strict=True):
        points, _ = backproject(np.where(depth <= depth_max, depth, 0), sequence.intrinsics, stride=stride)
        chunks.append(transform_points(pose, points))
    return np.concatenate(chunks)


# --------------------------------------------------------------------------------------------- fusion


def test_fused_mesh_is_not_empty(mesh: Mesh) -> None:
    """Fails on an empty mesh (the legacy ScalableTSDFVolume of open3d 0.20 silently integrates nothing)."""
    assert len(mesh.triangles) > 1000
    assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape[1] == 3
    assert mesh.triangles.dtype == np.int64 and mesh.triangles.max() < len(mesh.vertices)
    assert mesh.colors.shape == mesh.vertices.shape
    assert mesh.colors.min() >= 0.0 and mesh.colors.max() <= 1.0


def test_vertices_lie_on_the_true_surface(sequence: SyntheticSequence, mesh: Mesh) -> None:
    distance = surface_distance(sequence, mesh.vertices)
    # Measured: mean 1.3 mm, 95% 2.8 mm. A half-pixel error in the intrinsics handed to Open3D gives 5.4 mm.
    assert distance.mean() < 0.15 * VOXEL, distance.mean()
    assert np.percentile(distance, 95) < 0.5 * VOXEL, np.percentile(distance, 95)


def test_fscore_on_the_observed_region(sequence: SyntheticSequence, mesh: Mesh) -> None:
    metrics = mesh_accuracy_completeness(mesh.vertices, observed_points(sequence, DEPTH_MAX), threshold=0.05)
    assert metrics["accuracy"] < 1.5 * VOXEL
    assert metrics["precision"] > 0.95
    assert metrics["recall"] > 0.9
    assert metrics["fscore"] > 0.9


def test_images_subsampled_for_fusion_give_the_same_surface(sequence: SyntheticSequence) -> None:
    """``fuse.width`` half the images' width (160 of 320 pixels, each under a voxel at these depths): vertices as
    close to the true surface, and the observed region as complete."""
    half = dataclasses.replace(CONFIG, width=160)
    mesh = fuse_frames(zip(sequence.colors, sequence.depths, strict=True), sequence.poses, sequence.intrinsics, half)
    distance = surface_distance(sequence, mesh.vertices)
    assert distance.mean() < 0.15 * VOXEL and np.percentile(distance, 95) < 0.5 * VOXEL
    metrics = mesh_accuracy_completeness(mesh.vertices, observed_points(sequence, DEPTH_MAX), threshold=0.05)
    assert metrics["recall"] > 0.9 and metrics["precision"] > 0.95


def test_colours_match_the_rendered_images(sequence: SyntheticSequence, mesh: Mesh) -> None:
    errors = []
    for k in (0, 15, 29):
        cam = transform_points(invert_pose(sequence.poses[k]), mesh.vertices)
        uv, z = project(cam, sequence.intrinsics)
        u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        inside = (z > 0) & (u >= 0) & (u < sequence.intrinsics.width) & (v >= 0) & (v < sequence.intrinsics.height)
        idx = np.flatnonzero(inside)
        depth = sequence.depths[k][v[idx], u[idx]]
        visible = idx[np.abs(depth - z[idx]) < 0.5 * VOXEL]
        image = sequence.colors[k][v[visible], u[visible]] / 255.0
        errors.append(np.abs(mesh.colors[visible] - image).mean(axis=1))
    errors = np.concatenate(errors)
    assert len(errors) > 5000
    # Measured: median 0.008, mean 0.026 (texture finer than a voxel is averaged away).
    assert np.median(errors) < 0.03, np.median(errors)
    assert errors.mean() < 0.05, errors.mean()


def test_depth_beyond_depth_max_is_ignored(sequence: SyntheticSequence, mesh: Mesh) -> None:
    depth_max = 2.0
    config = FuseConfig(voxel_size=VOXEL, depth_max=depth_max)
    near = fuse_frames(zip(sequence.colors, sequence.depths, strict=True), sequence.poses, sequence.intrinsics, config)
    assert 1000 < len(near.triangles) < 0.8 * len(mesh.triangles)
    closest = np.full(len(near.vertices), np.inf)  # smallest depth at which some camera saw each vertex
    for pose in sequence.poses:
        uv, z = project(transform_points(invert_pose(pose), near.vertices), sequence.intrinsics)
        inside = (z > 0) & np.all(
            (uv > -0.5) & (uv < [sequence.intrinsics.width - 0.5, sequence.intrinsics.height - 0.5]), axis=1
        )
        closest[inside] = np.minimum(closest[inside], z[inside])
    assert closest.max() < depth_max + VOXEL


def test_streams_frames_every_kth_with_progress(sequence: SyntheticSequence) -> None:
    calls: list[tuple[int, int]] = []

    def frames():
        for i in range(len(sequence)):
            yield Frame(i, float(i), sequence.colors[i], sequence.depths[i], sequence.intrinsics)

    config = FuseConfig(voxel_size=VOXEL, depth_max=DEPTH_MAX, every_kth=3, weight_threshold=2.0)
    mesh = fuse_frames(
        frames(), sequence.poses, sequence.intrinsics, config, progress=lambda i, n: calls.append((i, n))
    )
    assert calls == [(i, 10) for i in range(1, 11)]
    assert len(mesh.triangles) > 1000


def test_frame_and_pose_counts_must_match(sequence: SyntheticSequence) -> None:
    frames = list(zip(sequence.colors[:3], sequence.depths[:3], strict=True))
    with pytest.raises(ValueError, match="3 frames for 4 poses"):
        fuse_frames(frames, sequence.poses[:4], sequence.intrinsics, CONFIG)
    with pytest.raises(ValueError, match="more frames than poses"):
        fuse_frames(frames, sequence.poses[:2], sequence.intrinsics, CONFIG)
    with pytest.raises(ValueError, match="do not match the intrinsics"):
        fuse_frames([(sequence.colors[0], sequence.depths[0][:, :-1])], sequence.poses[:1], sequence.intrinsics)


def test_no_valid_depth_gives_an_empty_mesh(sequence: SyntheticSequence) -> None:
    frames = [(c, np.zeros_like(d)) for c, d in zip(sequence.colors[:3], sequence.depths[:3], strict=True)]
    assert fuse_frames(frames, sequence.poses[:3], sequence.intrinsics, CONFIG).is_empty


# ------------------------------------------------------------------------------------ fragment removal


def grid_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A flat n x n vertex grid (2 (n-1)^2 triangles) in the z = 0 plane, 1 cm spacing."""
    x, y = np.meshgrid(np.arange(n) * 0.01, np.arange(n) * 0.01)
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return vertices, np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])


def test_remove_small_fragments_drops_a_tiny_separate_piece() -> None:
    big_v, big_t = grid_mesh(20)  # 722 triangles
    tiny_v = np.array([[1.0, 1.0, 1.0], [1.01, 1.0, 1.0], [1.0, 1.01, 1.0], [1.0, 1.0, 1.01]])
    tiny_t = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    # Put the tiny piece's vertices first, so the big piece's indices must be renumbered.
    vertices = np.concatenate([tiny_v, big_v])
    triangles = np.concatenate([big_t + len(tiny_v), tiny_t])
    colors = np.zeros_like(vertices)
    colors[len(tiny_v) :, 0] = 1.0  # big piece red, tiny piece black
    cleaned = remove_small_fragments(Mesh(vertices, triangles, colors), min_triangles=10)
    assert len(cleaned.triangles) == len(big_t) and len(cleaned.vertices) == len(big_v)
    np.testing.assert_allclose(cleaned.vertices[cleaned.triangles], big_v[big_t])
    assert np.all(cleaned.colors[:, 0] == 1.0)
    # Relative limit: a second, half-size piece survives 0.4 but not 0.6 of the largest.
    half_v, half_t = grid_mesh(15)
    two = Mesh(
        np.concatenate([big_v, half_v + 5.0]),
        np.concatenate([big_t, half_t + len(big_v)]),
        np.zeros((len(big_v) + len(half_v), 3)),
    )
    assert len(remove_small_fragments(two, 1, 0.4).triangles) == len(big_t) + len(half_t)
    assert len(remove_small_fragments(two, 1, 0.6).triangles) == len(big_t)
    assert remove_small_fragments(two, 0).triangles is two.triangles  # off: unchanged


def plant_sphere(sequence: SyntheticSequence, frames: range, centre: np.ndarray, radius: float):
    """Colours and depths with a floating white sphere (world centre, radius metres) drawn into ``frames``."""
    colors, depths = sequence.colors.copy(), sequence.depths.copy()
    K_inv = np.linalg.inv(sequence.intrinsics.K)
    h, w = sequence.depths.shape[1:]
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1) @ K_inv.T  # camera frame, z = 1
    for k in frames:
        R, c = sequence.poses[k][:3, :3], sequence.poses[k][:3, 3]
        d = rays @ R.T  # world directions; the camera z of a point at c + s d is s
        oc = c - centre
        b = d @ oc
        disc = b**2 - (d * d).sum(axis=1) * (oc @ oc - radius**2)
        s = (-b - np.sqrt(np.maximum(disc, 0))) / (d * d).sum(axis=1)
        hit = ((disc > 0) & (s > 0)).reshape(h, w)
        depth = depths[k]
        closer = hit & ((depth == 0) | (s.reshape(h, w) < depth))
        depth[closer] = s.reshape(h, w)[closer]
        colors[k][closer] = 255
    return colors, depths


def test_fusion_removes_a_planted_floating_fragment(sequence: SyntheticSequence) -> None:
    pose = sequence.poses[27]
    centre = pose[:3, 3] + 0.8 * pose[:3, 2]  # 0.8 m in front of camera 27, far from any surface
    radius = 0.04
    colors, depths = plant_sphere(sequence, range(24, 30), centre, radius)

    unfiltered = dataclasses.replace(CONFIG, min_fragment_triangles=0)
    kept = fuse_frames(zip(colors, depths, strict=True), sequence.poses, sequence.intrinsics, unfiltered)
    near = np.linalg.norm(kept.vertices - centre, axis=1) < radius + 2 * VOXEL
    assert near.sum() > 0, "the planted sphere should be in the unfiltered mesh"

    filtered = dataclasses.replace(CONFIG, min_fragment_triangles=300)  # the sphere makes about 150
    cleaned = fuse_frames(zip(colors, depths, strict=True), sequence.poses, sequence.intrinsics, filtered)
    assert not np.any(np.linalg.norm(cleaned.vertices - centre, axis=1) < radius + 2 * VOXEL)
    assert len(cleaned.triangles) > 0.95 * len(kept.triangles)


# --------------------------------------------------------------------------------------------- metrics


def test_mesh_metrics_on_known_offsets() -> None:
    rng = np.random.default_rng(0)
    ref = rng.uniform(size=(2000, 3))
    same = mesh_accuracy_completeness(ref, ref, threshold=0.01)
    assert same == {"accuracy": 0.0, "completeness": 0.0, "precision": 1.0, "recall": 1.0, "fscore": 1.0}

    plane_x, plane_y = np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 101))
    plane = np.stack([plane_x.ravel(), plane_y.ravel(), np.zeros(plane_x.size)], axis=1)
    lifted = plane + [0.0, 0.0, 0.03]
    metrics = mesh_accuracy_completeness(lifted, plane, threshold=0.05)
    assert metrics["accuracy"] == pytest.approx(0.03) and metrics["completeness"] == pytest.approx(0.03)
    assert metrics["fscore"] == 1.0
    assert mesh_accuracy_completeness(lifted, plane, threshold=0.02)["fscore"] == 0.0

    half = plane[plane[:, 0] < 0.5 - 1e-9]  # predicted only half of the reference
    partial = mesh_accuracy_completeness(half, plane, threshold=0.005)
    assert partial["precision"] == 1.0 and partial["accuracy"] == 0.0
    assert partial["recall"] == pytest.approx(len(half) / len(plane))
    assert partial["fscore"] == pytest.approx(2 * partial["recall"] / (1 + partial["recall"]))

    empty = mesh_accuracy_completeness(np.zeros((0, 3)), plane)
    assert empty["fscore"] == 0.0 and empty["accuracy"] == np.inf
    with pytest.raises(ValueError, match="empty"):
        mesh_accuracy_completeness(plane, np.zeros((0, 3)))


def test_the_main_segment_is_fused_with_each_frame_decoded_once(sequence: SyntheticSequence) -> None:
    """The moving-pixel mask reads frames up to 40 positions away: each frame is still decoded once."""
    frames = FrameCache(sequence.to_sequence(), capacity=1)
    n = len(sequence.poses)
    mesh, stats = fuse_main_segment(frames, np.arange(n), sequence.poses, sequence.intrinsics, CONFIG)
    assert frames.decodes == n and stats["frames"] == n and len(mesh.triangles) > 1000
    assert stats["moving_share"] < 0.02  # a static room: almost nothing is seen through
    # ... and what its mesh loses as seen through is 1% of it: the TSDF's bulges behind silhouettes, off the surface.
    assert stats["ghost_vertices"] < 0.02 * stats["vertices"]


def test_frames_held_from_an_earlier_decode_are_not_decoded_again(sequence: SyntheticSequence) -> None:
    """An earlier stage's decodes hold the frames at the fuse width until the byte budget is used (here 20 of
    30): the fuse stage decodes only the other 10, and its mesh is the one it makes decoding all 30."""
    config = dataclasses.replace(CONFIG, width=160)
    n, frame_bytes = len(sequence.poses), 160 * 120 * (3 + 4)
    held = HeldFrames(config, max_bytes=20 * frame_bytes)
    earlier = FrameCache(sequence.to_sequence(), capacity=1, on_decode=held.keep)
    for i in range(n):
        earlier.get(i)
    assert held.nbytes == 20 * frame_bytes
    kept = held.take(3)
    assert kept is not None and kept.depth.shape == (120, 160) and kept.intrinsics.width == 160
    held.keep(3, kept)  # what fuse_main_segment will take
    frames = FrameCache(sequence.to_sequence(), capacity=1)
    mesh, stats = fuse_main_segment(frames, np.arange(n), sequence.poses, sequence.intrinsics, config, held=held)
    assert frames.decodes == stats["decoded"] == n - 20 and held.nbytes == 0
    fresh = FrameCache(sequence.to_sequence(), capacity=1)
    decoded, _ = fuse_main_segment(fresh, np.arange(n), sequence.poses, sequence.intrinsics, config)
    assert fresh.decodes == n and len(mesh.triangles) > 1000
    np.testing.assert_array_equal(mesh.vertices, decoded.vertices)
    np.testing.assert_array_equal(mesh.triangles, decoded.triangles)
    np.testing.assert_array_equal(mesh.colors, decoded.colors)


def test_fusion_frames_keep_the_depth_the_volume_leaves_out(sequence: SyntheticSequence) -> None:
    """Depth beyond fuse.depth_max is not integrated, but the moving-pixel test reads it: a person in front of a far
    wall is seen through only where the wall's depth is still there (the 640 x 480 crowd lost half its mask)."""
    frame = sequence.to_sequence()[0]
    assert (frame.depth > 1.0).any()
    taken = fusion_frame(frame, dataclasses.replace(CONFIG, width=160, depth_max=1.0))
    assert taken.depth.shape == (120, 160) and taken.intrinsics.width == 160
    np.testing.assert_array_equal(taken.depth, frame.depth[1::2, 1::2])  # every other pixel, nothing cut


def test_ghosts_the_pixel_mask_misses_are_cut_from_the_mesh(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the pixel mask reaching only 2 frames (so that it misses most of the moving objects), the mesh's vertices
    that a third of the views see through go, and precision against the static room rises over the mask alone."""
    moving = render_sequence(SyntheticConfig(n_frames=60, width=160, height=120, moving_objects=2, seed=2))
    n, surface = len(moving.poses), moving.observed_points()
    weak = dataclasses.replace(CONFIG, moving_neighbours=[2])

    def fused() -> tuple[Mesh, dict]:
        return fuse_main_segment(
            FrameCache(moving.to_sequence(), 8), np.arange(n), moving.poses, moving.intrinsics, weak
        )

    mesh, stats = fused()
    monkeypatch.setattr(fuse, "ghost_vertices", lambda vertices, *args: np.zeros(len(vertices), dtype=bool))
    masked_only, _ = fused()
    precision = mesh_accuracy_completeness(mesh.vertices, surface)["precision"]
    before = mesh_accuracy_completeness(masked_only.vertices, surface)["precision"]
    assert stats["ghost_vertices"] > 100
    assert precision > before + 0.02, (precision, before)


def test_a_camera_that_hardly_moves_is_fused_every_other_frame() -> None:
    """Frames within 1 cm and 1 degree of the last one fused add views the TSDF holds: every other one is skipped
    (never two in a row) and not even decoded, and the mesh is the one of all frames (the weight threshold halves)."""
    slow = render_sequence(SyntheticConfig(n_frames=30, width=160, height=120, deg_per_frame=0.25))
    n = len(slow.poses)
    steps = [invert_pose(a) @ b for a, b in zip(slow.poses[:-1], slow.poses[1:], strict=True)]
    assert max(np.linalg.norm(T[:3, 3]) for T in steps) < 0.005  # two steps stay within the 1 cm

    def fused(still_motion: float, neighbours: tuple[int, ...] = (5, 10, 20, 40)) -> tuple[Mesh, dict, int]:
        frames = FrameCache(slow.to_sequence(), capacity=1)
        config = dataclasses.replace(CONFIG, still_motion=still_motion, moving_neighbours=list(neighbours))
        mesh, stats = fuse_main_segment(frames, np.arange(n), slow.poses, slow.intrinsics, config)
        return mesh, stats, frames.decodes

    mesh, stats, decodes = fused(0.01)
    every, every_stats, every_decodes = fused(0.0)
    assert (stats["frames"], stats["duplicate_views"], decodes) == (n // 2, n // 2, n // 2)
    # The farthest neighbour (3) of a fused frame is a skipped one: the fused one beyond it is read, and only once.
    assert fused(0.01, (2, 3))[2] == n // 2
    assert (every_stats["frames"], every_stats["duplicate_views"], every_decodes) == (n, 0, n)
    same = mesh_accuracy_completeness(mesh.vertices, every.vertices, VOXEL)
    assert same["precision"] > 0.97 and same["recall"] > 0.97, same
