"""Trajectory metrics: association, Umeyama, ATE, view alignment and RPE."""

from __future__ import annotations

import math

import numpy as np
import pytest

from recon.evaluate.trajectory import associate, ate, rpe, umeyama_alignment, view_alignment
from recon.geometry import make_pose, quaternion_to_matrix, so3_exp
from recon.types import Trajectory


def rot_z(deg: float) -> np.ndarray:
    return so3_exp(np.array([0.0, 0.0, np.radians(deg)]))


def random_trajectory(n: int = 60, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = [make_pose(quaternion_to_matrix(rng.normal(size=4)), rng.normal(size=3)) for _ in range(n)]
    return Trajectory(np.arange(n) * 0.1, np.stack(poses))


def transformed(traj: Trajectory, T: np.ndarray, times: np.ndarray | None = None) -> Trajectory:
    """The same camera path expressed in another world frame: T @ pose."""
    return Trajectory(traj.timestamps if times is None else times, T @ traj.poses)


def line_trajectory(n: int, step: float = 1.0) -> Trajectory:
    """Identity rotations, positions (k * step, 0, 0), timestamps k."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n) * step
    return Trajectory(np.arange(n, dtype=float), poses)


# ---------------------------------------------------------------------------------------- associate


def test_associate_jittered_timestamps() -> None:
    rng = np.random.default_rng(0)
    t_a = np.arange(0.0, 10.0, 0.1)
    t_b = t_a + rng.uniform(-0.005, 0.005, len(t_a))
    perm = rng.permutation(len(t_b))
    t_b_shuffled = np.concatenate([t_b[perm], [20.0, 30.0]])  # two with no partner
    ia, ib = associate(t_a, t_b_shuffled, max_dt=0.02)
    assert np.array_equal(ia, np.arange(len(t_a)))
    assert np.array_equal(perm[ib], np.arange(len(t_a)))


def test_associate_is_one_to_one_and_greedy() -> None:
    # b = 1.00 is closest to a = 1.005 (dt 0.005) and to a = 0.99 (dt 0.01): the closer pair wins,
    # a = 0.99 then takes b = 0.98 (dt 0.01).
    ia, ib = associate(np.array([0.99, 1.005]), np.array([0.98, 1.0]), max_dt=0.02)
    assert list(zip(ia, ib, strict=True)) == [(0, 0), (1, 1)]
    ia, ib = associate(np.array([1.0, 1.01]), np.array([1.004]), max_dt=0.02)
    assert list(zip(ia, ib, strict=True)) == [(0, 0)]
    ia, ib = associate(np.array([0.0]), np.array([0.5]), max_dt=0.02)
    assert len(ia) == len(ib) == 0


# ------------------------------------------------------------------------------------------ umeyama


def test_umeyama_recovers_known_similarity() -> None:
    rng = np.random.default_rng(1)
    R = quaternion_to_matrix(rng.normal(size=4))
    t = np.array([1.0, -2.0, 3.0])
    src = rng.normal(size=(30, 3))
    R_est, t_est, s_est = umeyama_alignment(src, 2.5 * src @ R.T + t, with_scale=True)
    assert np.allclose(R_est, R, atol=1e-10) and np.allclose(t_est, t, atol=1e-10)
    assert s_est == pytest.approx(2.5, abs=1e-10)
    R_est, t_est, s_est = umeyama_alignment(src, src @ R.T + t)
    assert np.allclose(R_est, R, atol=1e-10) and np.allclose(t_est, t, atol=1e-10) and s_est == 1.0


def test_umeyama_never_returns_a_reflection() -> None:
    rng = np.random.default_rng(2)
    src = rng.normal(size=(20, 3))
    mirrored = src * np.array([1.0, 1.0, -1.0])
    R, _, _ = umeyama_alignment(src, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)


# ---------------------------------------------------------------------------------------------- ATE


def test_ate_of_rigidly_moved_copy_is_zero() -> None:
    gt = random_trajectory()
    T = make_pose(quaternion_to_matrix([0.3, -0.2, 0.9, 0.4]), [5.0, -3.0, 2.0])
    result = ate(gt, transformed(gt, T))
    assert result.rmse < 1e-9 and result.max < 1e-9
    assert result.matched == len(gt)
    assert np.allclose(result.alignment @ T, np.eye(4), atol=1e-9)  # maps the estimate back onto gt


def test_view_alignment_recovers_the_rotation_of_a_straight_path() -> None:
    # Camera centres on a line: the ATE's position-only fit cannot tell a rotation about the line; the
    # view alignment, which also sees where the cameras look, recovers it exactly.
    gt = line_trajectory(10, step=0.01)
    T = make_pose(so3_exp(np.array([0.7, 0.0, 0.0])) @ rot_z(20.0), [1.0, 2.0, -0.5])
    est = transformed(gt, T)
    assert np.allclose(view_alignment(gt, est) @ T, np.eye(4), atol=1e-9)
    with pytest.raises(ValueError, match="no ground-truth"):
        view_alignment(gt, Trajectory(gt.timestamps + 100.0, est.poses))


def test_ate_constant_offset_without_alignment() -> None:
    gt = random_trajectory(n=10)
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[:4, 0, 3] += 0.3  # 4 of 10 poses 0.3 m off along x
    result = ate(gt, est, align=False)
    assert result.rmse == pytest.approx(0.3 * math.sqrt(0.4), abs=1e-12)
    assert result.mean == pytest.approx(0.12, abs=1e-12)
    assert result.max == pytest.approx(0.3, abs=1e-12)
    assert result.median == pytest.approx(0.0, abs=1e-12)
    assert result.std == pytest.approx(math.sqrt(0.4 * 0.09 - 0.12**2), abs=1e-12)
    assert np.array_equal(result.alignment, np.eye(4))
    assert ate(gt, est, align=True).rmse > 0  # alignment can only absorb part of it


def test_ate_constant_offset_is_removed_by_alignment() -> None:
    gt = random_trajectory(n=10)
    est = transformed(gt, make_pose(np.eye(3), [0.3, 0.0, 0.0]))
    assert ate(gt, est, align=False).rmse == pytest.approx(0.3, abs=1e-12)
    assert ate(gt, est).rmse < 1e-12


def test_ate_scaled_square_hand_value() -> None:
    # gt: the corners of a square of side 2; est: a square of side 4 in a rotated, shifted frame.
    # Rigid alignment is best with the centres and axes aligned, so each corner is sqrt(2) off;
    # with scale the error vanishes and s = 0.5.
    corners = np.array([[1, 1, 0], [1, -1, 0], [-1, -1, 0], [-1, 1, 0]], dtype=float)
    gt_poses = np.tile(np.eye(4), (4, 1, 1))
    gt_poses[:, :3, 3] = corners
    gt = Trajectory(np.arange(4.0), gt_poses)
    T = make_pose(quaternion_to_matrix([0.1, 0.7, -0.3, 0.6]), [10.0, 0.0, -4.0])
    est_poses = gt_poses.copy()
    est_poses[:, :3, 3] *= 2.0
    est = transformed(Trajectory(gt.timestamps, est_poses), T)
    rigid = ate(gt, est)
    assert rigid.rmse == pytest.approx(math.sqrt(2.0), abs=1e-9)
    assert np.allclose(rigid.errors, math.sqrt(2.0), atol=1e-9)
    similar = ate(gt, est, with_scale=True)
    assert similar.rmse < 1e-9 and similar.scale == pytest.approx(0.5, abs=1e-12)


def test_ate_associates_by_time() -> None:
    gt = random_trajectory(n=30)
    jitter = np.random.default_rng(3).uniform(-0.004, 0.004, 30)
    est = Trajectory(gt.timestamps + jitter, gt.poses).subset(np.arange(0, 30, 2))
    result = ate(gt, est)
    assert result.matched == 15 and result.rmse < 1e-9
    assert np.array_equal(result.gt_index, np.arange(0, 30, 2))
    with pytest.raises(ValueError, match="no ground-truth and estimated timestamps"):
        ate(gt, Trajectory(gt.timestamps + 100.0, gt.poses))


# ---------------------------------------------------------------------------------------------- RPE


def test_rpe_of_rigidly_moved_copy_is_zero() -> None:
    gt = random_trajectory()
    result = rpe(gt, transformed(gt, make_pose(rot_z(40.0), [1.0, 2.0, 3.0])))
    assert result.trans_rmse < 1e-9 and result.rot_rmse < 1e-9
    assert result.count == len(gt) - 1


def test_rpe_translation_step_hand_value() -> None:
    n = 11
    gt = line_trajectory(n)
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[5:, 1, 3] += 0.1  # one step (4 -> 5) is 0.1 m off along y; all others are exact
    result = rpe(gt, est, delta=1)
    assert result.count == 10
    assert result.trans_errors[4] == pytest.approx(0.1, abs=1e-12)
    assert result.trans_rmse == pytest.approx(0.1 / math.sqrt(10), abs=1e-12)
    assert result.trans_mean == pytest.approx(0.01, abs=1e-12)
    assert result.trans_median == pytest.approx(0.0, abs=1e-12)
    assert result.rot_rmse == pytest.approx(0.0, abs=1e-9)
    # Pairs 2 apart: the error shows in pairs (3, 5) and (4, 6), 2 of 9.
    two = rpe(gt, est, delta=2)
    assert two.count == 9 and two.trans_mean == pytest.approx(0.2 / 9, abs=1e-12)


def test_rpe_rotation_step_hand_value() -> None:
    n = 6
    gt = Trajectory(np.arange(n, dtype=float), np.tile(np.eye(4), (n, 1, 1)))
    est = Trajectory(gt.timestamps, gt.poses.copy())
    est.poses[3:, :3, :3] = rot_z(10.0)  # the camera turns 10 deg between frames 2 and 3
    result = rpe(gt, est)
    assert np.allclose(result.rot_errors, [0, 0, 10, 0, 0], atol=1e-9)
    assert result.rot_mean == pytest.approx(2.0, abs=1e-9)
    assert result.rot_rmse == pytest.approx(10 / math.sqrt(5), abs=1e-9)
    assert result.trans_rmse == pytest.approx(0.0, abs=1e-12)


def test_rpe_in_seconds_matches_frames() -> None:
    gt = random_trajectory(n=40)  # 10 Hz
    rng = np.random.default_rng(4)
    est_poses = gt.poses.copy()
    est_poses[:, :3, 3] += rng.normal(scale=0.01, size=(40, 3))
    est = Trajectory(gt.timestamps, est_poses)
    by_frames = rpe(gt, est, delta=5, unit="frames")
    by_seconds = rpe(gt, est, delta=0.5, unit="seconds")
    assert by_seconds.count == by_frames.count == 35
    assert np.array_equal(by_seconds.pairs, by_frames.pairs)
    assert by_seconds.trans_rmse == pytest.approx(by_frames.trans_rmse, abs=1e-15)


def test_rpe_argument_errors() -> None:
    gt = line_trajectory(3)
    with pytest.raises(ValueError, match="no pose pairs"):
        rpe(gt, gt, delta=5)
    with pytest.raises(ValueError, match="integer"):
        rpe(gt, gt, delta=1.5)
    with pytest.raises(ValueError, match="unit"):
        rpe(gt, gt, unit="metres")
