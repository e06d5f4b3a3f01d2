"""The paper's pairwise metrics: rotation, translation and chamfer errors, their summary and table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from recon.evaluate.pairs import (
    chamfer_error_cm,
    format_table,
    pairwise_summary,
    rotation_error_deg,
    translation_error_cm,
)
from recon.geometry import make_pose, so3_exp


def rot_z(deg: float) -> np.ndarray:
    return so3_exp(np.array([0.0, 0.0, np.radians(deg)]))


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
