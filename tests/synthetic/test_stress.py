"""Stress versions of recordings: the rolled frames and their composed ground truth describe the same scene."""

from __future__ import annotations

import numpy as np
import pytest

from recon.geometry import backproject, invert_pose, nearest_pixels, transform_points
from recon.io import open_sequence
from recon.io.convert import convert_sequence
from recon.synthetic import SyntheticConfig, render_sequence, roll_schedule, rolled_sequence
from recon.types import Sequence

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
