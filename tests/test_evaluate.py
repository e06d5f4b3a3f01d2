"""Trajectory metrics (ATE, RPE, Umeyama, association) and the paper's pairwise metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from recon.evaluate import (
    associate,
    ate,
    chamfer_error_cm,
    depth_consistent_scale,
    format_table,
    pairwise_summary,
    rotation_error_deg,
    rpe,
    translation_error_cm,
    umeyama_alignment,
    view_alignment,
)
from recon.geometry import invert_pose, make_pose, quaternion_to_matrix, so3_exp
from recon.synthetic import SyntheticConfig, render_sequence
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


@pytest.mark.parametrize("stretch", [1.0, 1.25, 0.9])
def test_depth_consistent_scale_finds_how_much_the_translations_are_stretched(stretch: float) -> None:
    """Exact synthetic depth against its true poses whose translations are multiplied by ``stretch``: the depth
    agrees best with them shrunk back by 1 / stretch."""
    room = render_sequence(SyntheticConfig(n_frames=40, width=160, height=120))
    poses = room.poses.copy()
    poses[:, :3, 3] = poses[0, :3, 3] + stretch * (poses[:, :3, 3] - poses[0, :3, 3])
    pairs = [(room.depths[i], room.depths[i + 8], invert_pose(poses[i]) @ poses[i + 8]) for i in range(0, 32, 4)]
    result = depth_consistent_scale(pairs, room.intrinsics)
    assert result.pairs == 8
    assert result.scale == pytest.approx(1.0 / stretch, abs=0.01)
    assert result.disagreement.min() < 0.5 * result.disagreement.max()
    with pytest.raises(ValueError, match="no frame pairs"):
        depth_consistent_scale([], room.intrinsics)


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


# ----------------------------------------------------------------------------------------- pairwise


def test_rotation_error_hand_values() -> None:
    assert rotation_error_deg(rot_z(90.0), np.eye(3)) == pytest.approx(90.0, abs=1e-9)
    assert rotation_error_deg(rot_z(30.0), rot_z(-15.0)) == pytest.approx(45.0, abs=1e-9)
    assert rotation_error_deg(np.diag([1.0, -1.0, -1.0]), np.eye(3)) == pytest.approx(180.0)
    stack = rotation_error_deg(np.stack([make_pose(rot_z(5.0), [0, 0, 0])] * 2), np.eye(4))
    assert np.allclose(stack, [5.0, 5.0], atol=1e-9)


def test_translation_error_hand_values() -> None:
    assert translation_error_cm(np.array([0.03, 0.04, 0.0]), np.zeros(3)) == pytest.approx(5.0)
    T = make_pose(np.eye(3), [1.0, 2.0, 2.0])
    assert translation_error_cm(T, np.eye(4)) == pytest.approx(300.0)


def test_chamfer_hand_values() -> None:
    T = make_pose(rot_z(20.0), [0.1, 0.2, 0.3])
    cloud = np.random.default_rng(5).normal(size=(500, 3))
    assert chamfer_error_cm(cloud, T, T) == 0.0
    shift = make_pose(np.eye(3), [0.02, 0.0, 0.0])
    # One point, moved 2 cm: 2 cm each way.
    assert chamfer_error_cm(np.zeros((1, 3)), shift, np.eye(4)) == pytest.approx(4.0)
    # Points at x = 0, 1, 2 m against x = 0.6, 1.6, 2.6 m: nearest distances 0.6, 0.4, 0.4 each way.
    line = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    moved = make_pose(np.eye(3), [0.6, 0.0, 0.0])
    assert chamfer_error_cm(line, moved, np.eye(4)) == pytest.approx(2 * 1.4 / 3 * 100)
    # The two poses enter symmetrically.
    assert chamfer_error_cm(line, np.eye(4), moved) == pytest.approx(2 * 1.4 / 3 * 100)


def test_chamfer_subsampling_is_deterministic() -> None:
    cloud = np.random.default_rng(6).uniform(-1, 1, size=(20000, 3))
    T = make_pose(rot_z(3.0), [0.01, 0.0, 0.0])
    a = chamfer_error_cm(cloud, T, np.eye(4), max_points=2000)
    assert a == chamfer_error_cm(cloud, T, np.eye(4), max_points=2000)
    assert a > 0
    with pytest.raises(ValueError, match="empty"):
        chamfer_error_cm(np.zeros((0, 3)), T, T)


def test_pairwise_summary_thresholds_and_failures() -> None:
    rot = np.array([1.0, 5.0, 7.0, 30.0, 90.0])
    trans = np.array([1.0, 5.0, 12.0, 25.0, 40.0])
    chamfer = np.array([0.5, 1.0, 4.0, 9.0, 50.0])
    s = pairwise_summary(rot, trans, chamfer)
    assert s["pairs"] == 5 and s["failed"] == 0
    assert (s["rot_acc_5"], s["rot_acc_10"], s["rot_acc_45"]) == (40.0, 60.0, 80.0)  # thresholds inclusive
    assert (s["trans_acc_5"], s["trans_acc_10"], s["trans_acc_25"]) == (40.0, 40.0, 80.0)
    assert (s["chamfer_acc_1"], s["chamfer_acc_5"], s["chamfer_acc_10"]) == (40.0, 60.0, 80.0)
    assert s["rot_mean"] == pytest.approx(26.6) and s["rot_median"] == 7.0
    assert s["trans_mean"] == pytest.approx(16.6) and s["trans_median"] == 12.0
    assert s["chamfer_mean"] == pytest.approx(12.9) and s["chamfer_median"] == 4.0

    # A failed pair is wrong in every accuracy even when its (identity-pose) errors are small,
    # and its errors still count in the means and medians.
    failed = np.array([True, False, False, False, False])
    f = pairwise_summary(rot, trans, chamfer, failed)
    assert f["failed"] == 1
    assert (f["rot_acc_5"], f["trans_acc_5"], f["chamfer_acc_1"]) == (20.0, 20.0, 20.0)
    assert f["rot_acc_45"] == 60.0
    assert f["rot_mean"] == s["rot_mean"] and f["chamfer_median"] == s["chamfer_median"]
    expected_keys = {
        "pairs",
        "failed",
        *(f"rot_{k}" for k in ("acc_5", "acc_10", "acc_45", "mean", "median")),
        *(f"trans_{k}" for k in ("acc_5", "acc_10", "acc_25", "mean", "median")),
        *(f"chamfer_{k}" for k in ("acc_1", "acc_5", "acc_10", "mean", "median")),
    }
    assert set(f) == expected_keys


def test_pairwise_summary_empty_and_mismatched() -> None:
    s = pairwise_summary(np.zeros(0), np.zeros(0), np.zeros(0))
    assert s["pairs"] == 0 and math.isnan(s["rot_acc_5"]) and math.isnan(s["trans_mean"])
    with pytest.raises(ValueError, match="same length"):
        pairwise_summary(np.zeros(2), np.zeros(3), np.zeros(2))


def test_format_table() -> None:
    table = format_table({"learned": {"rot_acc_5": 92.74, "pairs": 10}, "sift": {"rot_acc_5": 55.2}}, label="method")
    assert table.splitlines() == [
        "| method | rot_acc_5 | pairs |",
        "|---|---|---|",
        "| learned | 92.7 | 10 |",
        "| sift | 55.2 |  |",
    ]
