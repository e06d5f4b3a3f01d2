"""evaluate_pairs on small synthetic sequences whose errors can be computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from recon.errors import ReconError
from recon.geometry import invert_pose, make_pose, so3_exp
from recon.pairwise import make_method
from recon.pairwise.evaluation import evaluate_pairs, format_summary_table, gt_pairs, pair_roll_deg
from recon.types import Frame, Intrinsics, PairResult, Sequence, Trajectory

INTRINSICS = Intrinsics(10.0, 10.0, 4.0, 4.0, 8, 8)
POINT_DEPTH = 2.0
"""Each frame has one valid depth pixel, at the principal point (4, 4): the point (0, 0, 2) in its camera."""


def _load(i: int) -> tuple[np.ndarray, np.ndarray]:
    depth = np.zeros((8, 8), np.float32)
    depth[4, 4] = POINT_DEPTH
    return np.zeros((8, 8, 3), np.uint8), depth


STEP = make_pose(so3_exp([0.0, np.radians(3.0), 0.0]), [0.04, 0.0, 0.0])
"""The camera's motion from each frame to the next (in its own frame): 3 deg about y, 4 cm along x."""


def _poses(n: int) -> np.ndarray:
    """Camera-to-world poses ``T_world_k = STEP^k``, so every pair (i, i + g) has ``T_a_b = STEP^g``."""
    return np.stack([np.linalg.matrix_power(STEP, k) for k in range(n)])


def _sequence(n: int, gt_frames: list[int] | None = None) -> Sequence:
    poses = _poses(n)
    gt_frames = list(range(n)) if gt_frames is None else gt_frames
    return Sequence(
        name="synthetic",
        format="test",
        intrinsics=INTRINSICS,
        timestamps=np.arange(n, dtype=np.float64),
        load=_load,
        ground_truth=Trajectory(np.array(gt_frames, dtype=np.float64), poses[gt_frames]),
        ground_truth_index=np.array(gt_frames),
    )


def test_identity_summary_matches_a_hand_computation() -> None:
    # Pairs (i, i + 2) all have T_a_b = STEP @ STEP: 6 deg about y and t = R_step t_step + t_step.
    # With T_a_b = I the rotation error is 6 deg, the translation error |t| and, for the one point p,
    # the chamfer error 2 |T_gt p - p| (each cloud's single point is the other's nearest).
    evaluation = evaluate_pairs(_sequence(7), make_method("identity"), gap=2)
    R_step, t_step = STEP[:3, :3], STEP[:3, 3]
    R_gt, t_gt = R_step @ R_step, R_step @ t_step + t_step
    trans = 100 * np.linalg.norm(t_gt)
    p = np.array([0.0, 0.0, POINT_DEPTH])
    chamfer = 2 * 100 * np.linalg.norm(R_gt @ p + t_gt - p)
    summary = evaluation.summary
    assert [(r.i, r.j) for r in evaluation.records] == [(0, 2), (1, 3), (2, 4), (3, 5), (4, 6)]
    assert summary["pairs"] == 5 and summary["failed"] == 0
    assert summary["rot_mean"] == pytest.approx(6.0) and summary["rot_median"] == pytest.approx(6.0)
    assert summary["trans_mean"] == pytest.approx(trans) and summary["trans_median"] == pytest.approx(trans)
    assert summary["chamfer_mean"] == pytest.approx(chamfer) and summary["chamfer_median"] == pytest.approx(chamfer)
    assert (summary["rot_acc_5"], summary["rot_acc_10"], summary["rot_acc_45"]) == (0.0, 100.0, 100.0)
    assert (summary["trans_acc_5"], summary["trans_acc_10"], summary["trans_acc_25"]) == (0.0, 100.0, 100.0)
    expected_chamfer_acc = [100.0 * (chamfer <= t) for t in (1, 5, 10)]
    assert [summary[f"chamfer_acc_{t}"] for t in (1, 5, 10)] == expected_chamfer_acc
    assert summary["ms_median"] >= 0.0


class _OracleFailingOn:
    """Returns the ground-truth pose (it reads it from the frames), except on pairs starting at ``fail``."""

    name = "oracle"

    def __init__(self, fail: set[int]) -> None:
        self.fail = fail

    def register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        if frame_a.index in self.fail:
            return PairResult.failed("planted failure", seconds=0.5)
        T = invert_pose(frame_a.T_world_cam) @ frame_b.T_world_cam
        return PairResult(T_a_b=T, success=True, confidence=1.0, seconds=0.002)


def test_failed_pairs_count_as_wrong_with_the_identity_errors() -> None:
    evaluation = evaluate_pairs(_sequence(7), _OracleFailingOn({1}), gap=2)
    summary = evaluation.summary
    assert summary["failed"] == 1
    for key in ("rot_acc_5", "rot_acc_45", "trans_acc_5", "trans_acc_25", "chamfer_acc_1", "chamfer_acc_10"):
        assert summary[key] == pytest.approx(80.0)
    failed = [r for r in evaluation.records if r.failed]
    assert [(r.i, r.reason) for r in failed] == [(1, "planted failure")]
    assert failed[0].rot_err_deg == pytest.approx(6.0) and failed[0].trans_err_cm == pytest.approx(8.0, abs=0.01)
    assert summary["rot_median"] == pytest.approx(0.0, abs=1e-5)
    assert summary["ms_median"] == pytest.approx(2.0)


def test_pairs_need_ground_truth_on_both_frames_and_respect_stride_and_max_pairs() -> None:
    sequence = _sequence(8, gt_frames=[0, 1, 2, 4, 5, 6, 7])  # frame 3 has no pose
    assert gt_pairs(sequence, gap=2) == [(0, 2), (2, 4), (4, 6), (5, 7)]
    assert gt_pairs(sequence, gap=2, stride=2) == [(0, 2), (2, 4), (4, 6)]
    assert gt_pairs(sequence, gap=2, max_pairs=2) == [(0, 2), (2, 4)]
    evaluation = evaluate_pairs(sequence, make_method("identity"), gap=2, stride=2)
    assert evaluation.summary["pairs"] == 3


def test_no_ground_truth_or_too_short_is_a_recon_error() -> None:
    no_gt = Sequence("plain", "test", INTRINSICS, np.arange(30.0), _load)
    with pytest.raises(ReconError, match="ground-truth"):
        evaluate_pairs(no_gt, make_method("identity"))
    with pytest.raises(ReconError, match="too short"):
        evaluate_pairs(_sequence(20), make_method("identity"), gap=20)


def test_progress_and_as_dict() -> None:
    calls: list[tuple[int, int]] = []
    evaluation = evaluate_pairs(
        _sequence(5), make_method("identity"), gap=2, progress=lambda d, t: calls.append((d, t))
    )
    assert calls == [(1, 3), (2, 3), (3, 3)]
    as_dict = evaluation.as_dict()
    assert as_dict["method"] == "identity" and len(as_dict["records"]) == 3 and as_dict["summary"]["pairs"] == 3


def test_summary_table_has_one_row_per_method() -> None:
    summary = evaluate_pairs(_sequence(5), make_method("identity"), gap=2).summary
    table = format_summary_table({"identity": summary, "other": {**summary, "rot_acc_5": 42.0}})
    lines = table.strip().splitlines()
    assert len(lines) == 4 and lines[0].startswith("| method |")
    assert lines[2].startswith("| identity |") and "| 42.0 |" in lines[3]


class _Fixed:
    """Answers one pose for every pair."""

    name = "fixed"

    def __init__(self, T: np.ndarray) -> None:
        self.T = T

    def register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        return PairResult(T_a_b=self.T, success=True, confidence=1.0)


def test_a_rolled_evaluation_rolls_frame_b_with_its_ground_truth() -> None:
    sequence = _sequence(7)
    # A method that sees the rolled frame b and its composed ground truth is exact ...
    exact = evaluate_pairs(sequence, _OracleFailingOn(set()), gap=2, roll_deg=60.0)
    assert exact.summary["rot_median"] == pytest.approx(0.0, abs=1e-5)
    # ... and the unrolled relative pose is off by each pair's roll, seeded, within +-60 degrees.
    blind = evaluate_pairs(sequence, _Fixed(STEP @ STEP), gap=2, roll_deg=60.0)
    rolls = [abs(pair_roll_deg(60.0, 0, r.i, r.j)) for r in blind.records]
    np.testing.assert_allclose([r.rot_err_deg for r in blind.records], rolls, atol=1e-4)
    assert all(0 < roll <= 60 for roll in rolls) and len(set(rolls)) == len(rolls)
    unrolled = evaluate_pairs(sequence, _Fixed(STEP @ STEP), gap=2)  # the same pose is exact without the roll
    assert unrolled.summary["rot_median"] == pytest.approx(0.0, abs=1e-5)
