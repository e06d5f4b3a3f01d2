"""Each baseline on a real SUN3D pair against ground truth; direction convention; bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import recon
from recon.geometry import invert_pose, relative_pose, rotation_angle_deg
from recon.pairwise import make_method
from recon.types import Frame

# (method, max rotation error deg, max translation error cm) on SUN3D fragment-2 frames 0 and 10.
# Ground truth moves 1.1 deg / 14.1 cm between them, so the identity (or the inverse pose) fails these.
# Measured: sift 0.6 / 2.0, sift-refit 0.3 / 2.0, orb 3.0 / 5.8, fpfh 1.1 / 4.3, odometry-p2p 0.4 / 1.9,
# odometry-hybrid 0.8 / 1.7.
BOUNDS = [
    ("sift", 5.0, 5.0),
    ("sift-refit", 5.0, 5.0),
    ("orb", 5.0, 10.0),
    ("fpfh", 5.0, 10.0),
    ("odometry-p2p", 5.0, 5.0),
    ("odometry-hybrid", 5.0, 5.0),
]
FAILING_INPUT_METHODS = [name for name, _, _ in BOUNDS]


@pytest.fixture(scope="module")
def pair(shared_data: Path) -> tuple[Frame, Frame]:
    sequence = recon.open_sequence(shared_data / "sun3d-studyroom" / "fragment-2-rgbd-frames")
    return sequence[0], sequence[10]


def _errors(T_pred: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error cm)."""
    return float(rotation_angle_deg(T_pred[:3, :3] @ T_gt[:3, :3].T)), 100 * float(
        np.linalg.norm(T_pred[:3, 3] - T_gt[:3, 3])
    )


@pytest.mark.parametrize(("name", "max_rot", "max_trans"), BOUNDS)
def test_baseline_on_a_real_pair(pair: tuple[Frame, Frame], name: str, max_rot: float, max_trans: float) -> None:
    frame_a, frame_b = pair
    T_gt = relative_pose(frame_a.T_world_cam, frame_b.T_world_cam)  # maps camera b into camera a
    result = make_method(name).register(frame_a, frame_b)
    assert result.success, result.reason
    rot, trans = _errors(result.T_a_b, T_gt)
    assert rot < max_rot and trans < max_trans, f"{name}: {rot:.2f} deg, {trans:.2f} cm"
    assert 0.0 < result.confidence <= 1.0
    assert result.seconds > 0.0
    info = result.information
    assert info.shape == (6, 6) and np.all(np.isfinite(info))
    np.testing.assert_allclose(info, info.T, rtol=1e-6, atol=1e-6 * np.abs(info).max())
    assert np.linalg.eigvalsh(info).min() > 0


@pytest.mark.parametrize("name", ["sift-refit", "odometry-p2p"])
def test_swapping_the_frames_inverts_the_pose(pair: tuple[Frame, Frame], name: str) -> None:
    frame_a, frame_b = pair
    method = make_method(name)
    forward = method.register(frame_a, frame_b)
    backward = method.register(frame_b, frame_a)
    assert forward.success and backward.success
    rot, trans = _errors(forward.T_a_b, invert_pose(backward.T_a_b))
    assert rot < 1.0 and trans < 2.0, f"{name}: {rot:.2f} deg, {trans:.2f} cm"


def test_correspondences_are_in_their_own_camera_frames(pair: tuple[Frame, Frame]) -> None:
    frame_a, frame_b = pair
    result = make_method("sift-refit").register(frame_a, frame_b)
    T_gt = relative_pose(frame_a.T_world_cam, frame_b.T_world_cam)
    moved = result.points_b @ T_gt[:3, :3].T + T_gt[:3, 3]
    assert len(result.points_a) >= 8 and len(result.weights) == len(result.points_a)
    assert np.median(np.linalg.norm(moved - result.points_a, axis=1)) < 0.05


@pytest.mark.parametrize("name", FAILING_INPUT_METHODS)
def test_blank_depth_fails_with_a_reason(pair: tuple[Frame, Frame], name: str) -> None:
    frame_a, frame_b = pair
    blank = replace(frame_b, depth=np.zeros_like(frame_b.depth))
    result = make_method(name).register(frame_a, blank)
    assert not result.success and result.reason
    np.testing.assert_array_equal(result.T_a_b, np.eye(4))
    assert result.confidence == 0.0 and np.all(np.isfinite(result.information))


@pytest.mark.parametrize("name", ["sift", "orb"])
def test_textureless_images_fail_with_a_reason(pair: tuple[Frame, Frame], name: str) -> None:
    frame_a, frame_b = pair
    grey = replace(frame_b, color=np.full_like(frame_b.color, 128))
    result = make_method(name).register(frame_a, grey)
    assert not result.success and "keypoints" in result.reason
    np.testing.assert_array_equal(result.T_a_b, np.eye(4))


def test_non_finite_depth_is_not_an_exception(pair: tuple[Frame, Frame]) -> None:
    frame_a, frame_b = pair
    depth = frame_b.depth.copy()
    depth[::2] = np.nan
    for name in ("sift", "fpfh", "odometry-p2p"):
        result = make_method(name).register(frame_a, replace(frame_b, depth=depth))
        assert np.all(np.isfinite(result.T_a_b)) and np.all(np.isfinite(result.information))
