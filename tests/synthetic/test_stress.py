"""Stress versions of recordings: the rolled frames and their composed ground truth describe the same scene; motion
blur smears each image along its camera's own motion, as far as the streak says."""

from __future__ import annotations

import numpy as np
import pytest

from recon.geometry import backproject, invert_pose, make_pose, nearest_pixels, so3_exp, transform_points
from recon.io import open_sequence
from recon.io.convert import convert_sequence
from recon.synthetic import (
    SyntheticConfig,
    motion_blurred_sequence,
    render_sequence,
    roll_schedule,
    rolled_sequence,
    walkers_sequence,
)
from recon.types import Frame, Intrinsics, Sequence, Trajectory

ANGLES = np.array([0.0, 35.0, -50.0])


@pytest.fixture(scope="module")
def upright() -> Sequence:
    config = SyntheticConfig(n_frames=len(ANGLES), width=160, height=120, seed=1, depth_noise_std=0.0)
    return render_sequence(config).to_sequence()


def test_the_schedule_swings_the_camera_as_fast_as_it_says() -> None:
    angles = roll_schedule(241)
    steps = np.abs(np.diff(angles))
    assert angles[0] == 0.0
    assert angles.max() == pytest.approx(60.0) and angles.min() == pytest.approx(-60.0)
    # 2 pi x 60 / 120 degrees a frame at the steepest, about 94 deg/s at 30 fps.
    assert 3.0 < steps.max() <= 2 * np.pi * 60 / 120
    assert np.allclose(angles[:121], angles[120:])
    with pytest.raises(ValueError, match="period_frames"):
        roll_schedule(10, period_frames=0)


@pytest.mark.parametrize("i", [1, 2])
def test_a_rolled_frame_seen_from_its_composed_pose_lands_on_the_upright_frames_surface(upright, i) -> None:
    rolled = rolled_sequence(upright, ANGLES)
    frame, original = rolled[i], upright[i]
    points, _ = backproject(frame.depth, frame.intrinsics)
    world = transform_points(frame.T_world_cam, points)
    # Into the upright camera, read its depth where each rolled point falls.
    in_upright = transform_points(invert_pose(original.T_world_cam), world)
    rows, cols, inside = nearest_pixels(in_upright, original.intrinsics, *original.depth.shape)
    z = original.depth[rows, cols]
    err = np.abs(z - in_upright[inside, 2])[z > 0]
    assert len(err) > 0.5 * frame.depth.size
    assert np.median(err) < 0.01
    # The same scene turned: the images differ, and the corners the upright frame never saw have no depth.
    assert not np.allclose(frame.color, original.color)
    assert frame.depth[0, 0] == 0 and frame.depth[-1, -1] == 0


def test_an_unrolled_frame_is_the_recorded_one_and_the_angles_must_match(upright) -> None:
    rolled = rolled_sequence(upright, ANGLES)
    assert np.array_equal(rolled[0].depth, upright[0].depth)
    assert np.allclose(rolled[0].T_world_cam, upright[0].T_world_cam)
    assert "rolled" in rolled.name
    with pytest.raises(ValueError, match="2 roll angles for a sequence of 3 frames"):
        rolled_sequence(upright, ANGLES[:2])


def test_a_rolled_copy_written_as_a_tum_folder_reads_back_with_its_composed_poses(upright, tmp_path) -> None:
    rolled = rolled_sequence(upright, ANGLES)
    back = open_sequence(convert_sequence(rolled, tmp_path / "rolled", "tum"))
    assert len(back) == len(upright)
    assert np.allclose(back.ground_truth.poses, rolled.ground_truth.poses, atol=1e-4)
    assert np.abs(back[2].depth - rolled[2].depth).max() < 1e-3  # 5000 units a metre


LINE_COLUMNS = (40, 120)
"""Bright vertical lines on black: one on each half of a 160 x 120 image."""


def _lines_sequence(motion: np.ndarray, depth_left: float, depth_right: float) -> Sequence:
    """Three frames of the same image (vertical lines at ``LINE_COLUMNS``, a horizontal one at row 30), the camera
    moving by ``motion`` (4, 4, camera i to i + 1) a frame; depth ``depth_left`` / ``depth_right`` metres by half."""
    color = np.zeros((120, 160, 3), dtype=np.uint8)
    color[:, list(LINE_COLUMNS)] = 200
    color[30, :] = 200
    depth = np.full((120, 160), depth_left, dtype=np.float32)
    depth[:, 80:] = depth_right
    poses = np.stack([np.eye(4), motion, motion @ motion])
    return Sequence(
        name="lines",
        format="test",
        intrinsics=Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120),
        timestamps=np.arange(3) / 30.0,
        load=lambda i: (color.copy(), depth.copy()),
        ground_truth=Trajectory(np.arange(3) / 30.0, poses),
    )


def _spread(row: np.ndarray, column: int) -> int:
    """Pixels within 15 of ``column`` that the line at it reaches (brighter than 2 of its 200)."""
    return int((row[column - 15 : column + 16] > 2).sum())


def test_a_turning_camera_smears_lines_across_its_motion_by_the_streak_and_keeps_the_light() -> None:
    yaw = make_pose(so3_exp(np.array([0.0, np.radians(2.0), 0.0])), np.zeros(3))
    sequence = _lines_sequence(yaw, 2.0, 2.0)
    sharp = sequence[1].color[..., 0].astype(np.float64)
    blurred_frame = motion_blurred_sequence(sequence, streak_frames=3.0, samples=15)[1]
    blurred = blurred_frame.color[..., 0].astype(np.float64)
    row = blurred[90]
    for column in LINE_COLUMNS:
        # A yaw moves a pixel x from the centre by fx (1 + (x / fx)^2) radians: 3 frames of it, plus bilinear's pixel;
        # centred where the line was, its light kept.
        expected = 3.0 * 100.0 * np.radians(2.0) * (1.0 + ((column - 79.5) / 100.0) ** 2) + 1.0
        assert abs(_spread(row, column) - expected) <= 1.5
        near = np.abs(np.arange(160) - column) <= 15
        assert abs(np.average(np.arange(160)[near], weights=row[near]) - column) < 0.5
        assert row[column - 15 : column + 16].sum() == pytest.approx(
            sharp[90, column - 15 : column + 16].sum(), rel=0.05
        )
    # Along the motion nothing moves across it: the horizontal line stays one row thick.
    assert blurred[30, 60] > 150 and blurred[26:29, 60].max() < 5 and blurred[32:35, 60].max() < 5
    assert np.array_equal(blurred_frame.depth, sequence[1].depth)
    assert np.allclose(blurred_frame.T_world_cam, sequence[1].T_world_cam)


def test_a_sliding_camera_blurs_the_near_surface_more_than_the_far_one() -> None:
    slide = make_pose(np.eye(3), np.array([0.02, 0.0, 0.0]))  # 2 px a frame at 1 m, 0.5 px at 4 m
    blurred = motion_blurred_sequence(_lines_sequence(slide, 1.0, 4.0), streak_frames=5.0, samples=21)
    row = blurred[2].color[90, :, 0]  # the last frame: its motion from the one before
    near, far = _spread(row, LINE_COLUMNS[0]), _spread(row, LINE_COLUMNS[1])
    assert abs(near - 11) <= 1.5 and far <= 5  # 10 and 2.5 px of motion, plus bilinear's pixel


def test_no_streak_keeps_the_images_and_blur_needs_every_frames_pose() -> None:
    sequence = _lines_sequence(make_pose(np.eye(3), np.array([0.05, 0.0, 0.0])), 1.0, 1.0)
    assert np.array_equal(motion_blurred_sequence(sequence, streak_frames=0.0)[1].color, sequence[1].color)
    no_pose = Sequence("bare", "test", sequence.intrinsics, sequence.timestamps, sequence.load)
    with pytest.raises(ValueError, match="bare: motion blur needs a ground-truth pose for every frame"):
        motion_blurred_sequence(no_pose)
    with pytest.raises(ValueError, match="streak_frames"):
        motion_blurred_sequence(sequence, streak_frames=-1.0)


PILLAR = slice(20, 36)
"""Columns of a pillar 0.5 m from the camera, in front of a wall 4 m away."""


def _wall_and_pillar(n_frames: int = 121) -> Sequence:
    """A camera at 30 fps looking at a textured wall 4 m away with a pillar 0.5 m away (a hole in its depth at rows
    50-52, columns 26-28), sliding 1 cm a frame sideways; 160 x 120 pixels, fx 200."""
    rng = np.random.default_rng(3)
    color = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    depth = np.full((120, 160), 4.0, dtype=np.float32)
    depth[:, PILLAR] = 0.5
    depth[50:53, 26:29] = 0.0
    poses = np.stack([make_pose(np.eye(3), np.array([0.01 * i, 0.0, 0.0])) for i in range(n_frames)])
    times = np.arange(n_frames) / 30.0
    return Sequence(
        name="wall",
        format="test",
        intrinsics=Intrinsics(200.0, 200.0, 79.5, 59.5, 160, 120),
        timestamps=times,
        load=lambda i: (color.copy(), depth.copy()),
        ground_truth=Trajectory(times, poses),
    )


def _drawn(walked: Frame, recorded: Frame) -> np.ndarray:
    return np.any(walked.color != recorded.color, axis=2) | (walked.depth != recorded.depth)


def test_a_walker_crosses_the_view_in_front_of_the_wall_behind_the_pillar_at_walking_speed() -> None:
    recorded = _wall_and_pillar()
    walked = walkers_sequence(recorded, count=1, seed=0)
    crossing = walked[60]
    drawn = _drawn(crossing, recorded[60])
    assert drawn.mean() > 0.03
    # Between the camera and the wall, at 50-80% of the median depth (4 m), never in front of the pillar nor in
    # the hole in its depth.
    assert np.all((crossing.depth[drawn] > 0.5 * 4.0 - 0.3) & (crossing.depth[drawn] < 0.8 * 4.0 + 0.3))
    behind = 0
    for i in range(0, 121, 4):
        drawn = _drawn(walked[i], recorded[i])
        assert not drawn[:, PILLAR].any()
        behind += bool(drawn[:, : PILLAR.start].any() and drawn[:, PILLAR.stop :].any())
    assert behind  # it did pass behind the pillar: seen on both sides of it at once
    # It walks: its points (world frame) move sideways at a walking speed over the 10 frames (1/3 s) around frame 60.
    centres = []
    for i in (55, 65):
        frame = walked[i]
        points, _ = backproject(np.where(_drawn(frame, recorded[i]), frame.depth, 0.0), frame.intrinsics)
        centres.append(np.median(transform_points(frame.T_world_cam, points), axis=0))
    speed = np.linalg.norm(centres[1] - centres[0]) / (10 / 30.0)
    assert 0.5 < speed < 1.4
    assert abs(centres[1][1] - centres[0][1]) < 0.05  # level: it walks, it does not climb
    # Two seconds before, it is out of view; the camera's ground truth is the recording's.
    assert not _drawn(walked[0], recorded[0]).any()
    assert np.allclose(walked.ground_truth.poses, recorded.ground_truth.poses)


def test_walkers_are_drawn_the_same_for_a_seed_and_need_every_frames_pose() -> None:
    recorded = _wall_and_pillar()
    a, b = walkers_sequence(recorded, count=2, seed=4)[40], walkers_sequence(recorded, count=2, seed=4)[40]
    assert np.array_equal(a.color, b.color) and np.array_equal(a.depth, b.depth)
    bare = Sequence("bare", "test", recorded.intrinsics, recorded.timestamps, recorded.load)
    with pytest.raises(ValueError, match="bare: drawing walkers needs a ground-truth pose for every frame"):
        walkers_sequence(bare)
