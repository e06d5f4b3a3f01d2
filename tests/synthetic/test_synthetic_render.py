"""Synthetic sequences (render, through scene and texture): depth/pose/colour consistency between views, texture,
determinism, the loop, IO."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest

from recon.errors import ConfigError
from recon.geometry import backproject, project, relative_pose, rotation_angle_deg, transform_points
from recon.synthetic.render import (
    SyntheticConfig,
    SyntheticSequence,
    camera_path,
    render_sequence,
    sample_surface,
    write_synthetic,
)
from recon.synthetic.scene import ROOM_SIZE, make_scene

W, H = 320, 240


@pytest.fixture(scope="module")
def seq() -> SyntheticSequence:
    return render_sequence(SyntheticConfig(n_frames=26, width=W, height=H, seed=0))


def _reproject(seq: SyntheticSequence, i: int, j: int) -> dict[str, np.ndarray]:
    """Frame i's valid pixels seen from frame j: projected depth, frame j's depth and colour there.

    Frame j's depth is interpolated bilinearly in inverse depth (exact inside a plane), its colour
    bilinearly. Only pixels projecting inside frame j are kept.
    """
    K = seq.intrinsics
    points, flat = backproject(seq.depths[i], K)
    uv, z = project(transform_points(relative_pose(seq.poses[j], seq.poses[i]), points), K)
    inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height - 1)
    uv, z, flat = uv[inside], z[inside], flat[inside]
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    a, b = uv[:, 0] - u0, uv[:, 1] - v0
    corners = [
        (v0, u0, (1 - a) * (1 - b)),
        (v0, u0 + 1, a * (1 - b)),
        (v0 + 1, u0, (1 - a) * b),
        (v0 + 1, u0 + 1, a * b),
    ]
    inv = 1.0 / seq.depths[j].astype(np.float64)
    color = seq.colors[j].astype(np.float64)
    inv_j = sum(wt * inv[r, c] for r, c, wt in corners)
    color_j = sum(wt[:, None] * color[r, c] for r, c, wt in corners)
    (r0, c0, _), (r1, c1, _), (r2, c2, _), (r3, c3, _) = corners
    mixed = np.abs(inv[r0, c0] + inv[r3, c3] - inv[r1, c1] - inv[r2, c2]) / inv[r0, c0]
    return {
        "z": z,
        "z_j": 1.0 / inv_j,
        "planar": mixed < 1e-5,  # the 2x2 neighbourhood in frame j lies on one plane
        "color_i": seq.colors[i].reshape(-1, 3)[flat].astype(np.float64),
        "color_j": color_j,
        "n_valid_i": np.array(len(points)),
    }


def test_shapes_and_types(seq: SyntheticSequence) -> None:
    n = 26
    assert seq.colors.shape == (n, H, W, 3) and seq.colors.dtype == np.uint8
    assert seq.depths.shape == (n, H, W) and seq.depths.dtype == np.float32
    assert seq.poses.shape == (n, 4, 4) and seq.poses.dtype == np.float64
    np.testing.assert_allclose(seq.timestamps, np.arange(n) / 30.0)
    K = seq.intrinsics
    assert (K.width, K.height, K.fx, K.fy, K.cx, K.cy) == (W, H, 262.5, 262.5, 159.5, 119.5)
    assert seq.surface_vertices.shape[1] == 3 and seq.surface_triangles.shape[1] == 3
    # A closed room: every pixel hits something, nothing closer than 0.3 m or beyond the room diagonal.
    assert (seq.depths > 0.3).all() and seq.depths.max() < np.linalg.norm(ROOM_SIZE)
    R = seq.poses[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0)


@pytest.mark.parametrize(("i", "j"), [(0, 5), (5, 0), (0, 20), (25, 5)])
def test_depth_consistent_with_poses(seq: SyntheticSequence, i: int, j: int) -> None:
    r = _reproject(seq, i, j)
    err = np.abs(r["z"] - r["z_j"])
    visible = err < 0.02 * r["z"]  # z-buffer test: occluded points lie clearly behind frame j's surface
    assert visible.sum() > 0.5 * r["n_valid_i"], "too little overlap"
    assert np.mean(err[visible] < 1e-4) > 0.95
    on_plane = visible & r["planar"]
    assert np.mean(err[on_plane] < 1e-4) > 0.995
    assert np.median(err[on_plane]) < 1e-5


@pytest.mark.parametrize(("i", "j"), [(0, 5), (0, 20), (25, 5)])
def test_colour_consistent_between_views(seq: SyntheticSequence, i: int, j: int) -> None:
    r = _reproject(seq, i, j)
    same = (np.abs(r["z"] - r["z_j"]) < 1e-4) & r["planar"]
    diff = np.abs(r["color_i"][same] - r["color_j"][same]).mean(axis=1)
    assert diff.mean() < 6.0
    assert np.median(diff) < 3.0


def test_frames_are_richly_textured(seq: SyntheticSequence) -> None:
    for frame in seq.colors[::5]:
        gray = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
        corners = cv2.goodFeaturesToTrack(gray, maxCorners=2000, qualityLevel=0.01, minDistance=5)
        assert corners is not None and len(corners) > 300
        blocks = gray[: H // 16 * 16, : W // 16 * 16].reshape(H // 16, 16, W // 16, 16).astype(np.float64)
        flat = blocks.std(axis=(1, 3)) < 4.0  # 16x16 blocks with (almost) no texture
        assert flat.mean() < 0.05
        assert len(cv2.ORB_create(nfeatures=1000).detect(gray)) > 500


def test_deterministic_by_seed() -> None:
    config = SyntheticConfig(n_frames=2, width=64, height=48, seed=3)
    a, b = render_sequence(config), render_sequence(config)
    np.testing.assert_array_equal(a.colors, b.colors)
    np.testing.assert_array_equal(a.depths, b.depths)
    np.testing.assert_array_equal(a.surface_vertices, b.surface_vertices)
    c = render_sequence(SyntheticConfig(n_frames=2, width=64, height=48, seed=4))
    assert np.abs(a.colors.astype(int) - c.colors).mean() > 10
    np.testing.assert_array_equal(a.poses, c.poses)  # the path does not depend on the seed


def test_path_loops_smoothly_inside_the_room() -> None:
    config = SyntheticConfig()
    n_loop = round(config.frames_per_loop)
    poses = camera_path(SyntheticConfig(n_frames=n_loop + 1))
    np.testing.assert_allclose(poses[-1], poses[0], atol=1e-9)
    step = np.array([relative_pose(poses[k], poses[k + 1]) for k in range(n_loop)])
    metres = np.linalg.norm(step[:, :3, 3], axis=1)
    degrees = rotation_angle_deg(step[:, :3, :3])
    assert metres.min() > 0.015 and metres.max() < 0.04
    assert degrees.min() > 0.3 and degrees.max() < 2.0
    # Halfway round, the camera is far from the start; at the end it is back.
    far = np.linalg.norm(poses[n_loop // 2, :3, 3] - poses[0, :3, 3])
    assert far > 2.0
    # Clear of every surface, inside the room.
    scene = make_scene(0)
    centres = poses[:, :3, 3]
    assert (np.abs(centres) < np.array(ROOM_SIZE) / 2 + [0, 0, ROOM_SIZE[2] / 2]).all() and (centres[:, 2] > 0).all()
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(scene.to_mesh())
    distance = rc.compute_distance(o3d.core.Tensor(centres.astype(np.float32))).numpy()
    assert distance.min() > 0.3


def test_depth_noise_and_range() -> None:
    base = SyntheticConfig(n_frames=1, width=80, height=60)
    clean = render_sequence(base).depths[0]
    noisy = render_sequence(SyntheticConfig(n_frames=1, width=80, height=60, depth_noise_std=0.005)).depths[0]
    rel = (noisy - clean) / clean**2
    assert 0.004 < rel.std() < 0.006 and abs(rel.mean()) < 0.001
    cut = render_sequence(SyntheticConfig(n_frames=1, width=80, height=60, max_depth=2.5)).depths[0]
    assert ((cut == 0) == (clean > 2.5)).all() and (cut == 0).any()
    np.testing.assert_array_equal(cut[cut > 0], clean[cut > 0])


def test_sample_surface_lies_on_the_mesh() -> None:
    scene = make_scene(0)
    mesh = scene.to_mesh()
    points = sample_surface(mesh, 5000, seed=1)
    assert points.shape == (5000, 3)
    np.testing.assert_allclose(points, sample_surface((scene.vertices, scene.triangles), 5000, seed=1), atol=1e-6)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    assert rc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy().max() < 1e-4
    # Area-uniform: about the floor's share of the total area lands on the floor.
    on_floor = np.mean(np.abs(points[:, 2]) < 1e-6)
    tri = scene.vertices[scene.triangles]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    floor_share = ROOM_SIZE[0] * ROOM_SIZE[1] / areas.sum()
    assert abs(on_floor - floor_share) < 0.03


def test_to_sequence_and_observed_points(seq: SyntheticSequence) -> None:
    sequence = seq.to_sequence()
    assert len(sequence) == len(seq) and sequence.has_ground_truth
    frame = sequence[3]
    np.testing.assert_array_equal(frame.color, seq.colors[3])
    np.testing.assert_array_equal(frame.T_world_cam, seq.poses[3])
    points = seq.observed_points(stride=8)
    assert points.shape[1] == 3 and len(points) == len(seq) * (H // 8) * (W // 8)


def test_config_validation() -> None:
    with pytest.raises(ConfigError):
        SyntheticConfig(n_frames=0)
    with pytest.raises(ConfigError):
        SyntheticConfig(width=320, height=240, intrinsics=SyntheticConfig().camera)
    with pytest.raises(ConfigError):
        SyntheticConfig(path_radii=(3.0, 1.0))


def test_write_synthetic_round_trip(tmp_path) -> None:
    pytest.importorskip("recon.io.readers.tum")
    from recon import open_sequence

    config = SyntheticConfig(n_frames=5, width=64, height=48, seed=2)
    expected = render_sequence(config)
    folder = write_synthetic(tmp_path / "synthetic", config)
    assert (folder / "surface.ply").is_file()
    mesh = o3d.t.io.read_triangle_mesh(str(folder / "surface.ply"))
    assert len(mesh.triangle.indices) == len(expected.surface_triangles)

    sequence = open_sequence(folder)
    assert len(sequence) == 5
    K, K_exp = sequence.intrinsics, expected.intrinsics
    assert (K.width, K.height) == (K_exp.width, K_exp.height)
    np.testing.assert_allclose([K.fx, K.fy, K.cx, K.cy], [K_exp.fx, K_exp.fy, K_exp.cx, K_exp.cy], atol=1e-6)
    assert sequence.has_ground_truth
    for i in range(5):
        frame = sequence[i]
        np.testing.assert_allclose(frame.T_world_cam, expected.poses[i], atol=1e-4)
        np.testing.assert_array_equal(frame.color, expected.colors[i])
        np.testing.assert_allclose(frame.depth, expected.depths[i], atol=1.5e-4)
