"""Moving objects and the panning camera of the synthetic room (render, through moving and scene): occlusion,
the static reference surface, texture that moves with the object, and defaults that change nothing."""

from __future__ import annotations

import numpy as np
import pytest

from recon.errors import ConfigError
from recon.geometry import backproject, invert_pose, project, relative_pose, rotation_angle_deg, transform_points
from recon.synthetic import make_scene
from recon.synthetic.render import SyntheticConfig, SyntheticSequence, camera_path, render_sequence, write_synthetic

W, H = 96, 72
N = 120


@pytest.fixture(scope="module")
def static() -> SyntheticSequence:
    return render_sequence(SyntheticConfig(n_frames=N, width=W, height=H))


@pytest.fixture(scope="module")
def moving() -> SyntheticSequence:
    return render_sequence(SyntheticConfig(n_frames=N, width=W, height=H, moving_objects=1))


def test_defaults_render_as_before(static: SyntheticSequence) -> None:
    """No moving objects and no pan: the sequence is the static scene cast at the camera path, bit for bit."""
    config = SyntheticConfig(n_frames=3, width=W, height=H, seed=1)
    explicit = render_sequence(SyntheticConfig(n_frames=3, width=W, height=H, seed=1, moving_objects=0))
    scene = make_scene(1)
    for i, pose in enumerate(camera_path(config)):
        color, depth = scene.render(pose, config.camera, shading=config.shading)
        np.testing.assert_array_equal(explicit.colors[i], color)
        np.testing.assert_array_equal(explicit.depths[i], depth)
        np.testing.assert_array_equal(explicit.poses[i], pose)
    assert explicit.moving_masks is None and explicit.object_poses is None
    assert static.moving_masks is None


def test_object_occludes_some_frames_and_is_nearer(static: SyntheticSequence, moving: SyntheticSequence) -> None:
    np.testing.assert_array_equal(moving.poses, static.poses)
    masks = moving.moving_masks
    assert masks is not None and masks.shape == (N, H, W)
    assert moving.object_poses is not None and moving.object_poses.shape == (1, N, 4, 4)
    seen = masks.reshape(N, -1).mean(axis=1)
    assert (seen == 0).any() and (seen > 0.01).any()  # in view in some frames, out of it in others
    # Where the object is seen it is nearer than the static surface behind it; elsewhere nothing changed.
    nearer = static.depths[masks] - moving.depths[masks]
    assert (nearer > 0).all() and np.median(nearer) > 0.2  # near the feet, only just in front of the floor
    np.testing.assert_array_equal(moving.depths[~masks], static.depths[~masks])
    np.testing.assert_array_equal(moving.colors[~masks], static.colors[~masks])
    assert (np.abs(moving.colors[masks].astype(int) - static.colors[masks]).sum(axis=-1) > 0).mean() > 0.9


def test_reference_surface_stays_static(static: SyntheticSequence, moving: SyntheticSequence, tmp_path) -> None:
    np.testing.assert_array_equal(moving.surface_vertices, static.surface_vertices)
    np.testing.assert_array_equal(moving.surface_triangles, static.surface_triangles)
    # observed_points leaves the object's pixels out: only static surface is observed.
    assert len(moving.observed_points(stride=1)) == (moving.depths > 0).sum() - moving.moving_masks.sum()
    from recon.io.formats.mesh import read_mesh

    folder = write_synthetic(tmp_path / "moving", SyntheticConfig(n_frames=2, width=32, height=24, moving_objects=2))
    surface = read_mesh(folder / "surface.ply")
    assert len(surface.triangles) == len(static.surface_triangles)


def test_object_texture_moves_with_it(moving: SyntheticSequence) -> None:
    """An object pixel of frame i, carried by the object's motion into frame j, has frame j's colour there."""
    masks, T_obj = moving.moving_masks, moving.object_poses[0]
    seen = np.flatnonzero(masks.reshape(N, -1).sum(axis=1) > 80)
    i, j = int(seen[len(seen) // 2]), int(seen[len(seen) // 2] + 2)
    K = moving.intrinsics
    depth_i = np.where(masks[i], moving.depths[i], 0.0).astype(np.float32)
    points, flat = backproject(depth_i, K)
    T_j_i = invert_pose(moving.poses[j]) @ T_obj[j] @ invert_pose(T_obj[i]) @ moving.poses[i]
    uv, z = project(transform_points(T_j_i, points), K)
    px = np.rint(uv).astype(int)
    inside = (px[:, 0] >= 0) & (px[:, 0] < K.width) & (px[:, 1] >= 0) & (px[:, 1] < K.height)
    px, z, flat = px[inside], z[inside], flat[inside]
    same = masks[j][px[:, 1], px[:, 0]] & (np.abs(moving.depths[j][px[:, 1], px[:, 0]] - z) < 0.01)
    assert same.sum() > 30
    color_i = moving.colors[i].reshape(-1, 3)[flat[same]].astype(float)
    color_j = moving.colors[j][px[same, 1], px[same, 0]].astype(float)
    assert np.median(np.abs(color_i - color_j).mean(axis=1)) < 20.0  # nearest pixel, not interpolated
    assert moving.colors[masks].std() > 10  # textured, not flat


def test_moving_objects_are_seeded() -> None:
    config = SyntheticConfig(n_frames=N, width=16, height=12, moving_objects=2, seed=5)
    a, b = render_sequence(config), render_sequence(config)
    np.testing.assert_array_equal(a.colors, b.colors)
    np.testing.assert_array_equal(a.object_poses, b.object_poses)
    c = render_sequence(SyntheticConfig(n_frames=N, width=16, height=12, moving_objects=2, seed=6))
    assert not np.allclose(a.object_poses, c.object_poses)
    # The objects stay on the floor, upright, inside the room and clear of the camera.
    for poses in a.object_poses:
        np.testing.assert_allclose(poses[:, 2, 3], 0.0)
        np.testing.assert_allclose(poses[:, :3, 2], np.broadcast_to([0.0, 0.0, 1.0], (N, 3)), atol=1e-12)
        assert (np.linalg.norm(poses[:, :2, 3] - a.poses[:, :2, 3], axis=1) > 0.5).all()


def test_pan_turns_the_view_only() -> None:
    slow = camera_path(SyntheticConfig(n_frames=20))
    fast = camera_path(SyntheticConfig(n_frames=20, pan_deg_per_frame=3.0))
    np.testing.assert_allclose(fast[:, :3, 3], slow[:, :3, 3])
    turn = [rotation_angle_deg(relative_pose(p[k], p[k + 1])[:3, :3]) for p in (slow, fast) for k in range(19)]
    assert max(turn[:19]) < 2.0 and min(turn[19:]) > 3.0
    np.testing.assert_array_equal(camera_path(SyntheticConfig(n_frames=20, pan_deg_per_frame=0.0)), slow)


def test_moving_config_validation() -> None:
    with pytest.raises(ConfigError):
        SyntheticConfig(moving_objects=-1)
    with pytest.raises(ConfigError):
        SyntheticConfig(moving_objects=1, path_radii=(2.0, 1.4))
    SyntheticConfig(path_radii=(2.0, 1.4))  # fine without moving objects
