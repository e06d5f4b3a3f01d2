"""Pose-graph optimisation: edge direction, information convention, robustness to wrong loop closures."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from recon.config import PoseGraphConfig, load_config
from recon.errors import ConfigError
from recon.evaluate import ate
from recon.geometry import invert_pose, make_pose, so3_exp
from recon.stages.optimize.posegraph import (
    adjoint,
    between_factor,
    information_left_to_right,
    information_right_to_left,
    optimize_pose_graph,
)
from recon.types import Edge, Trajectory

SIGMA_ROT, SIGMA_TRANS = 0.01, 0.02
"""Odometry / loop noise in the chain tests: radians and metres (left perturbation)."""


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(4, 4) pose Exp(xi), xi = (rotation, translation) as GTSAM orders it."""
    return gtsam.Pose3.Expmap(np.asarray(xi, dtype=np.float64)).matrix()


def se3_log(T: np.ndarray) -> np.ndarray:
    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(T)))


def random_pose(rng: np.random.Generator, angle: float = 1.0, distance: float = 2.0) -> np.ndarray:
    return make_pose(so3_exp(rng.normal(size=3) * angle), rng.normal(size=3) * distance)


def anisotropic_covariance(rng: np.random.Generator) -> np.ndarray:
    """A (6, 6) SPD covariance with sigmas from 1 mrad / 1 mm to 30 mrad / 50 mm and random correlations."""
    Q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    sigmas = np.array([0.001, 0.01, 0.03, 0.001, 0.02, 0.05])
    return Q @ np.diag(sigmas**2) @ Q.T


# ---------------------------------------------------------------------------------------- conventions


def test_single_edge_direction_node1_is_T_0_1() -> None:
    rng = np.random.default_rng(1)
    T_0_1 = random_pose(rng)
    edge = Edge(0, 1, T_0_1, np.eye(6) * 100.0, "odometry")
    result = optimize_pose_graph(np.stack([np.eye(4), np.eye(4)]), [edge], PoseGraphConfig())
    np.testing.assert_allclose(result.poses[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(result.poses[1], T_0_1, atol=1e-8)


def test_direction_with_non_identity_first_pose() -> None:
    rng = np.random.default_rng(2)
    T_world_0, T_0_1 = random_pose(rng), random_pose(rng)
    edge = Edge(0, 1, T_0_1, np.eye(6), "odometry")
    result = optimize_pose_graph(np.stack([T_world_0, np.eye(4)]), [edge])
    np.testing.assert_allclose(result.poses[0], T_world_0, atol=1e-9)
    np.testing.assert_allclose(result.poses[1], T_world_0 @ T_0_1, atol=1e-8)


def test_adjoint_matches_gtsam_and_conversion_round_trips() -> None:
    rng = np.random.default_rng(3)
    T = random_pose(rng)
    np.testing.assert_allclose(adjoint(T), gtsam.Pose3(T).AdjointMap(), atol=1e-12)
    xi = rng.normal(size=6) * 0.1
    np.testing.assert_allclose(T @ se3_exp(xi) @ invert_pose(T), se3_exp(adjoint(T) @ xi), atol=1e-12)
    info_left = np.linalg.inv(anisotropic_covariance(rng))
    info_right = information_left_to_right(info_left, T)
    np.testing.assert_allclose(information_right_to_left(info_right, T), info_left, rtol=1e-9, atol=1e-6)
    assert not np.allclose(info_right, info_left, rtol=0.1)  # the conversion matters for this pose


def test_conversion_formula_by_sampling() -> None:
    """Left-perturbation samples Exp(xi_L) T0, seen as right perturbations T0 Exp(xi_R): cov(xi_R) = Sigma_R."""
    rng = np.random.default_rng(4)
    T0 = random_pose(rng)
    sigma_left = anisotropic_covariance(rng) * 0.01  # small, so first order holds
    xi_left = rng.multivariate_normal(np.zeros(6), sigma_left, size=4000)
    xi_right = np.array([se3_log(invert_pose(T0) @ se3_exp(x) @ T0) for x in xi_left])
    sigma_right = np.linalg.inv(information_left_to_right(np.linalg.inv(sigma_left), T0))
    empirical = np.cov(xi_right.T)
    scale = np.sqrt(np.outer(np.diag(sigma_right), np.diag(sigma_right)))
    assert np.max(np.abs(empirical - sigma_right) / scale) < 0.1


def test_marginal_covariance_is_input_covariance_transported_by_adjoint() -> None:
    rng = np.random.default_rng(5)
    T_0_1 = random_pose(rng)
    sigma_left = anisotropic_covariance(rng)
    edge = Edge(0, 1, T_0_1, np.linalg.inv(sigma_left), "odometry")
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(np.full(6, 1e-9))))
    graph.add(between_factor(edge))
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3())
    values.insert(1, gtsam.Pose3(T_0_1))
    marginal = gtsam.Marginals(graph, values).marginalCovariance(1)  # right perturbation of x_1 = T_0_1
    A_inv = adjoint(invert_pose(T_0_1))
    expected = A_inv @ sigma_left @ A_inv.T
    np.testing.assert_allclose(marginal, expected, rtol=1e-6, atol=1e-12)
    assert not np.allclose(marginal, sigma_left, rtol=0.1, atol=1e-6)


def test_two_anisotropic_measurements_give_the_information_weighted_mean() -> None:
    """Two measurements Exp(a) T0 and Exp(b) T0 of T_0_1 with left informations I_a, I_b: to first order
    the optimum is Exp((I_a + I_b)^-1 (I_a a + I_b b)) T0 (hand-derived in the left tangent space)."""
    rng = np.random.default_rng(6)
    T0 = make_pose(so3_exp(np.array([0.4, -0.9, 0.7])), np.array([1.5, -2.0, 0.8]))
    a, b = rng.normal(size=6) * 1e-4, rng.normal(size=6) * 1e-4  # second-order terms ~1e-7
    info_a = np.linalg.inv(anisotropic_covariance(rng))
    info_b = np.linalg.inv(anisotropic_covariance(rng))
    edges = [
        Edge(0, 1, se3_exp(a) @ T0, info_a, "odometry"),
        Edge(0, 1, se3_exp(b) @ T0, info_b, "odometry"),
    ]
    result = optimize_pose_graph(np.stack([np.eye(4), T0]), edges, PoseGraphConfig(robust="none"))
    xi = se3_log(result.poses[1] @ invert_pose(T0))
    expected = np.linalg.solve(info_a + info_b, info_a @ a + info_b @ b)
    # Reading the informations as right-perturbation ones (no conversion) would give this instead:
    A = adjoint(T0)
    a_r, b_r = np.linalg.solve(A, a), np.linalg.solve(A, b)
    wrong = A @ np.linalg.solve(info_a + info_b, info_a @ a_r + info_b @ b_r)
    assert np.linalg.norm(wrong - expected) > 1e-4  # the test can tell the conventions apart
    np.testing.assert_allclose(xi, expected, atol=1e-6)


# ------------------------------------------------------------------------------------- robust chain


def true_chain(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) camera-to-world poses on a loop of radius 2 m, facing outwards, with some wobble."""
    poses = []
    for k in range(n):
        phi = 2 * np.pi * k / n
        R = so3_exp(np.array([0.0, 0.0, phi])) @ so3_exp(rng.normal(size=3) * 0.05)
        t = np.array([2.0 * np.cos(phi), 2.0 * np.sin(phi), 1.4 + 0.1 * np.sin(3 * phi)])
        poses.append(make_pose(R, t))
    return np.stack(poses)


def noisy_edge(gt: np.ndarray, i: int, j: int, kind: str, rng: np.random.Generator) -> Edge:
    sigmas = np.array([SIGMA_ROT] * 3 + [SIGMA_TRANS] * 3)
    T = se3_exp(rng.normal(size=6) * sigmas) @ invert_pose(gt[i]) @ gt[j]
    return Edge(i, j, T, np.diag(1.0 / sigmas**2), kind)


def wrong_edge(gt: np.ndarray, i: int, j: int, rng: np.random.Generator) -> Edge:
    """A confident but wrong loop (perceptual aliasing): claiming the two views coincide, or off by 10-45 degrees
    and 0.3-1.5 m. (Errors comparable to the odometry drift between i and j cannot be told from it reliably.)"""
    if rng.uniform() < 0.25:
        T = np.eye(4)
    else:
        axis, direction = rng.normal(size=3), rng.normal(size=3)
        angle, distance = np.radians(rng.uniform(10, 45)), rng.uniform(0.3, 1.5)
        error = make_pose(
            so3_exp(axis / np.linalg.norm(axis) * angle), direction / np.linalg.norm(direction) * distance
        )
        T = error @ invert_pose(gt[i]) @ gt[j]
    sigmas = np.array([SIGMA_ROT] * 3 + [SIGMA_TRANS] * 3)
    return Edge(i, j, T, np.diag(1.0 / sigmas**2), "loop")


def random_pairs(n: int, count: int, min_gap: int, rng: np.random.Generator) -> list[tuple[int, int]]:
    pairs: set[tuple[int, int]] = set()
    while len(pairs) < count:
        i, j = sorted(int(x) for x in rng.choice(n, size=2, replace=False))
        if j - i >= min_gap:
            pairs.add((j, i) if rng.uniform() < 0.5 else (i, j))
    return sorted(pairs)


def chain_problem(seed: int, n: int = 50, n_good: int = 8, n_wrong: int = 6):
    """Ground truth, odometry-chained initial poses and the edges (odometry, correct loops, wrong loops)."""
    rng = np.random.default_rng(seed)
    gt = true_chain(n, rng)
    odometry = [noisy_edge(gt, k, k + 1, "odometry", rng) for k in range(n - 1)]
    initial = [gt[0]]
    for edge in odometry:
        initial.append(initial[-1] @ edge.T_i_j)
    good = [
        noisy_edge(gt, i, j, "loop", rng) for i, j in [(n - 1, 0), (n - 2, 1)] + random_pairs(n, n_good - 2, 10, rng)
    ]
    wrong = [wrong_edge(gt, i, j, rng) for i, j in random_pairs(n, n_wrong, 5, rng)]
    return gt, np.stack(initial), odometry, good, wrong


def ate_rmse(gt: np.ndarray, est: np.ndarray) -> float:
    t = np.arange(len(gt), dtype=np.float64)
    return ate(Trajectory(t, gt), Trajectory(t, est)).rmse


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_gnc_rejects_every_wrong_loop_and_beats_odometry(seed: int) -> None:
    gt, initial, odometry, good, wrong = chain_problem(seed)
    edges = odometry + good + wrong
    result = optimize_pose_graph(initial, edges, PoseGraphConfig(robust="gnc"))

    first_good, first_wrong = len(odometry), len(odometry) + len(good)
    assert result.edge_inlier[:first_good].all()  # trusted edges are always inliers
    assert not result.edge_inlier[first_wrong:].any(), "a planted wrong loop was kept"
    assert result.edge_inlier[first_good:first_wrong].sum() >= len(good) - 1
    assert sorted(result.rejected_loops) == sorted(set(range(first_good, len(edges))) - set(result.kept_loops))
    assert all(not result.loop_inlier[(e.i, e.j)] for e in wrong)

    ate_odometry, ate_gnc = ate_rmse(gt, initial), ate_rmse(gt, result.poses)
    assert ate_gnc < 0.7 * ate_odometry, (ate_gnc, ate_odometry)
    assert result.final_error < result.initial_error


def test_gaussian_loops_are_corrupted_by_wrong_loops() -> None:
    gt, initial, odometry, good, wrong = chain_problem(0)
    edges = odometry + good + wrong
    plain = optimize_pose_graph(initial, edges, PoseGraphConfig(robust="none"))
    robust = optimize_pose_graph(initial, edges, PoseGraphConfig(robust="gnc"))
    assert plain.edge_inlier.all()
    assert ate_rmse(gt, robust.poses) < 0.5 * ate_rmse(gt, plain.poses)


def test_cauchy_runs_and_reports_weights() -> None:
    gt, initial, odometry, good, wrong = chain_problem(1)
    result = optimize_pose_graph(initial, odometry + good + wrong, PoseGraphConfig(robust="cauchy"))
    loops = result.loop_indices
    assert len(loops) == len(good) + len(wrong)
    assert np.all((result.edge_weight[loops] >= 0) & (result.edge_weight[loops] <= 1))
    assert np.all(result.edge_weight[: len(odometry)] == 1.0)


def test_without_loops_is_odometry_only() -> None:
    gt, initial, odometry, good, wrong = chain_problem(2)
    result = optimize_pose_graph(initial, odometry + good + wrong, PoseGraphConfig(include_loops=False))
    np.testing.assert_allclose(result.poses, initial, atol=1e-6)  # a chain: odometry alone is consistent
    assert not result.edge_inlier[len(odometry) :].any()


def test_gnc_keeps_all_consistent_loops() -> None:
    gt, initial, odometry, good, _ = chain_problem(3)
    result = optimize_pose_graph(initial, odometry + good)
    assert result.edge_inlier.all()
    assert ate_rmse(gt, result.poses) < ate_rmse(gt, initial)


# ------------------------------------------------------------------------------------------- errors


def test_disconnected_node_raises_or_keeps_its_initial_pose() -> None:
    rng = np.random.default_rng(7)
    poses = np.stack([random_pose(rng) for _ in range(4)])
    edges = [Edge(0, 1, invert_pose(poses[0]) @ poses[1], np.eye(6)), Edge(1, 2, np.eye(4), np.eye(6))]
    edges.append(Edge(3, 0, np.eye(4), np.eye(6), "loop"))  # loops do not connect: they may be rejected
    with pytest.raises(ValueError, match="not linked to node 0"):
        optimize_pose_graph(poses, edges)
    result = optimize_pose_graph(poses, edges, PoseGraphConfig(disconnected="anchor"))
    np.testing.assert_allclose(result.poses[3], poses[3], atol=1e-6)
    np.testing.assert_allclose(result.poses[1], poses[1], atol=1e-6)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="kind"):
        Edge(0, 1, np.eye(4), np.eye(6), "odom")
    with pytest.raises(ValueError, match="itself"):
        optimize_pose_graph(np.stack([np.eye(4)] * 2), [Edge(1, 1, np.eye(4), np.eye(6))])
    with pytest.raises(ValueError, match="outside"):
        optimize_pose_graph(np.stack([np.eye(4)] * 2), [Edge(0, 2, np.eye(4), np.eye(6))])
    with pytest.raises(ValueError, match="positive definite"):
        optimize_pose_graph(np.stack([np.eye(4)] * 2), [Edge(0, 1, np.eye(4), np.zeros((6, 6)))])
    with pytest.raises(ConfigError, match="robust"):  # checked when the configuration is loaded
        load_config(overrides=["optimize.robust=huber"])
    with pytest.raises(ConfigError, match="inlier_probability"):
        load_config(overrides=["optimize.inlier_probability=1.5"])
