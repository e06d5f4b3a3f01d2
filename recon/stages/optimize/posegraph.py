"""Pose-graph optimisation with GTSAM: odometry, bridge and loop edges, robust to wrong loop closures.

Nodes are frames with ``T_world_cam`` poses (camera-to-world, metres; see ``recon.types``). An edge
``Edge(i, j, T_i_j, information)`` (``recon.types``) says ``T_world_j = T_world_i @ T_i_j`` (``T_i_j`` maps points of
camera j into camera i), which is GTSAM's ``BetweenFactorPose3(i, j, T_i_j)``: its error is
``Log(T_i_j^-1 x_i^-1 x_j)``. (An Open3D edge (s, t, T) is ``Edge(t, s, T)``.)

Information convention. recon's information matrices (``PairResult.information``, ``Edge.information``)
are ordered (rotation, translation) like Open3D and GTSAM, but describe a perturbation on the LEFT of the
pose, as Open3D does: ``T = Exp(xi_L) T0``. GTSAM's ``Pose3`` perturbs on the RIGHT: ``T = T0 Exp(xi_R)``.
From ``Exp(xi_L) T0 = T0 Exp(xi_R)`` we get ``Exp(xi_R) = T0^-1 Exp(xi_L) T0 = Exp(Ad(T0^-1) xi_L)``, so

    xi_R = Ad(T0^-1) xi_L,    Sigma_R = Ad(T0^-1) Sigma_L Ad(T0^-1)^T,
    information_R = Sigma_R^-1 = Ad(T0)^T information_L Ad(T0)          (as Ad(T0^-1) = Ad(T0)^-1),

with the adjoint in (rotation, translation) order, the same as ``gtsam.Pose3.AdjointMap``:
``Ad(T) = [[R, 0], [skew(t) R, R]]``.

Robustness. Odometry and bridge edges and the prior on node 0 are trusted (``Edge.trusted``); skip and loop
edges may be wrong. With
``robust="gnc"`` the graph is solved by graduated non-convexity (``gtsam.GncLMOptimizer``, truncated least
squares), the trusted factors marked as known inliers, and a loop edge is kept when its final GNC weight
exceeds ``PoseGraphConfig.inlier_weight``; a last Levenberg-Marquardt solve over the trusted and the kept
edges gives the returned poses. ``robust="cauchy"`` puts a Cauchy kernel on the loop edges (plain LM) and
then calls a loop an outlier when its squared whitened residual exceeds the chi-square quantile at
``inlier_probability`` (6 degrees of freedom); ``robust="none"`` treats every edge as Gaussian.

Connectivity. Every node must be reachable from node 0 through odometry or bridge edges (loop edges may be
rejected, so they do not count). Otherwise ``PoseGraphConfig.disconnected`` decides: ``"error"`` raises a
ValueError naming the nodes; ``"anchor"`` keeps each other component where its initial poses put it, by a
prior on the component's first node at its initial pose (loop edges between components then fight those
priors and are usually rejected).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.special import chdtri  # the chi-square quantile; scipy.stats takes 1.5 s to import

from recon.config import PoseGraphConfig
from recon.geometry import skew
from recon.types import Edge

__all__ = [
    "PoseGraphResult",
    "adjoint",
    "between_factor",
    "information_left_to_right",
    "information_right_to_left",
    "optimize_pose_graph",
]

logger = logging.getLogger(__name__)


@dataclass
class PoseGraphResult:
    """The optimised trajectory and the verdict on each edge.

    poses: (N, 4, 4) float64 optimised ``T_world_cam`` (camera-to-world), metres; node 0 stays at its
    initial pose (up to the prior's sigma).
    edge_inlier: (E,) bool, aligned with the input edge list: trusted edges are always True; a loop edge is
    True when it was kept (False when rejected, or left out with ``include_loops=False``).
    edge_weight: (E,) float64 in [0, 1]: the robust solver's final weight of each edge (GNC weight, Cauchy
    weight of the final residual, 1 for Gaussian edges, 0 for edges left out).
    iterations: Levenberg-Marquardt iterations of the final solve (after GNC: the solve on kept edges).
    initial_error, final_error: GTSAM graph error (0.5 * sum of squared whitened residuals) of the final
    graph (prior, trusted edges and kept loops; Gaussian) at the initial and at the optimised poses.
    seconds: wall time of the whole optimisation. method: the ``robust`` setting used.
    """

    poses: np.ndarray
    edge_inlier: np.ndarray
    edge_weight: np.ndarray
    iterations: int
    initial_error: float
    final_error: float
    seconds: float
    method: str = "gnc"
    edges: list[Edge] = field(default_factory=list, repr=False)

    @property
    def loop_indices(self) -> list[int]:
        """Indices into ``edges`` of the edges the robust solver judged (skip and loop edges)."""
        return [k for k, e in enumerate(self.edges) if not e.trusted]

    @property
    def kept_loops(self) -> list[int]:
        """Indices into ``edges`` of the loop edges kept as inliers."""
        return [k for k in self.loop_indices if self.edge_inlier[k]]

    @property
    def rejected_loops(self) -> list[int]:
        """Indices into ``edges`` of the loop edges rejected (or left out)."""
        return [k for k in self.loop_indices if not self.edge_inlier[k]]

    @property
    def loop_inlier(self) -> dict[tuple[int, int], bool]:
        """``{(i, j): kept}`` for the loop edges; a pair with several loop edges is True only if all were kept."""
        out: dict[tuple[int, int], bool] = {}
        for k in self.loop_indices:
            key = (self.edges[k].i, self.edges[k].j)
            out[key] = out.get(key, True) and bool(self.edge_inlier[k])
        return out


# ------------------------------------------------------------------------------------- information maths


def adjoint(T: np.ndarray) -> np.ndarray:
    """(6, 6) adjoint of the (4, 4) pose T in (rotation, translation) order: ``[[R, 0], [skew(t) R, R]]``.

    Satisfies ``T Exp(xi) T^-1 = Exp(Ad(T) xi)``; equal to ``gtsam.Pose3(T).AdjointMap()``.
    """
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def information_left_to_right(information_left: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Information (6, 6) of pose T for a right perturbation (GTSAM) from one for a left perturbation (recon).

    ``information_R = Ad(T)^T information_L Ad(T)`` (module docstring). Both (rotation, translation).
    """
    A = adjoint(T)
    out = A.T @ information_left @ A
    return 0.5 * (out + out.T)


def information_right_to_left(information_right: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Inverse of ``information_left_to_right``: ``information_L = Ad(T^-1)^T information_R Ad(T^-1)``."""
    A_inv = np.linalg.inv(adjoint(T))
    out = A_inv.T @ information_right @ A_inv
    return 0.5 * (out + out.T)


def between_factor(edge: Edge, robust_kernel: gtsam.noiseModel.mEstimator.Base | None = None):
    """``gtsam.BetweenFactorPose3(i, j, T_i_j)`` with the edge's information converted to GTSAM's convention.

    Raises ValueError when the information matrix is not symmetric positive definite.
    """
    information = information_left_to_right(edge.information, edge.T_i_j)
    try:
        np.linalg.cholesky(information)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"{edge.kind} edge ({edge.i}, {edge.j}): information matrix is not positive definite"
        ) from None
    noise = gtsam.noiseModel.Gaussian.Information(information)
    if robust_kernel is not None:
        noise = gtsam.noiseModel.Robust.Create(robust_kernel, noise)
    return gtsam.BetweenFactorPose3(edge.i, edge.j, gtsam.Pose3(edge.T_i_j), noise)


# --------------------------------------------------------------------------------------------- optimiser


def optimize_pose_graph(
    initial_poses: np.ndarray, edges: list[Edge], config: PoseGraphConfig | None = None
) -> PoseGraphResult:
    """Optimise ``T_world_cam`` poses over the edges, robust to wrong loop edges (see the module docstring).

    initial_poses: (N, 4, 4) float64 ``T_world_cam`` (camera-to-world), metres; node 0 is held at its pose
    by a strong prior. edges: measurements between nodes in [0, N). Returns a ``PoseGraphResult`` whose
    ``poses`` are camera-to-world. Raises ValueError for bad inputs or (with ``disconnected="error"``) for
    nodes not linked to node 0 by trusted edges.
    """
    start = time.perf_counter()
    config = config if config is not None else PoseGraphConfig()
    poses = _check_poses(initial_poses)
    edges = list(edges)
    _check_edges(edges, len(poses))
    anchors = _anchor_nodes(len(poses), edges, config.disconnected)
    used = [k for k, e in enumerate(edges) if e.trusted or config.include_loops]
    loops = [k for k in used if not edges[k].trusted]
    initial = _initial_values(poses)

    weights = np.zeros(len(edges))
    weights[used] = 1.0
    if loops and config.robust == "gnc":
        weights[loops] = _gnc_loop_weights(poses, edges, used, anchors, initial, config)
        kept = [k for k in used if weights[k] > config.inlier_weight]
        graph = _build_graph(poses, edges, kept, anchors, config)
        values, iterations = _levenberg_marquardt(graph, initial, config)
    else:
        kernel = gtsam.noiseModel.mEstimator.Cauchy.Create(config.cauchy_scale) if config.robust == "cauchy" else None
        graph = _build_graph(poses, edges, used, anchors, config, loop_kernel=kernel)
        values, iterations = _levenberg_marquardt(graph, initial, config)
        kept = list(used)
        if kernel is not None:
            r2 = np.array([2.0 * between_factor(edges[k]).error(values) for k in loops])
            weights[loops] = 1.0 / (1.0 + r2 / config.cauchy_scale**2)
            outliers = {k for k, r in zip(loops, r2, strict=True) if r > chdtri(6, 1.0 - config.inlier_probability)}
            kept = [k for k in used if k not in outliers]
        graph = _build_graph(poses, edges, kept, anchors, config)

    inlier = np.zeros(len(edges), dtype=bool)
    inlier[kept] = True
    result = PoseGraphResult(
        poses=_values_to_poses(values, len(poses)),
        edge_inlier=inlier,
        edge_weight=weights,
        iterations=iterations,
        initial_error=float(graph.error(initial)),
        final_error=float(graph.error(values)),
        seconds=time.perf_counter() - start,
        method=config.robust,
        edges=edges,
    )
    logger.info(
        "pose graph (%s): %d nodes, %d edges, loops kept %d / rejected %d, error %.4g -> %.4g, %d iterations, %.2f s",
        config.robust,
        len(poses),
        len(edges),
        len(result.kept_loops),
        len(result.rejected_loops),
        result.initial_error,
        result.final_error,
        iterations,
        result.seconds,
    )
    return result


def _gnc_loop_weights(
    poses: np.ndarray,
    edges: list[Edge],
    used: list[int],
    anchors: list[int],
    initial: gtsam.Values,
    config: PoseGraphConfig,
) -> np.ndarray:
    """GNC (truncated least squares) weights in [0, 1] of the used loop edges, in the order of ``used``."""
    graph = _build_graph(poses, edges, used, anchors, config)
    n_priors = 1 + len(anchors)
    known_inliers = list(range(n_priors)) + [n_priors + m for m, k in enumerate(used) if edges[k].trusted]
    params = gtsam.GncLMParams(_lm_params(config))
    params.setLossType(gtsam.GncLossType.TLS)
    params.setKnownInliers(known_inliers)
    if config.gnc_max_iterations != params.maxIterations:  # GTSAM prints a warning on every call
        params.setMaxIterations(config.gnc_max_iterations)
    optimizer = gtsam.GncLMOptimizer(graph, initial, params)
    optimizer.setInlierCostThresholdsAtProbability(config.inlier_probability)
    optimizer.optimize()
    factor_weights = np.asarray(optimizer.getWeights(), dtype=np.float64)
    return np.array([factor_weights[n_priors + m] for m, k in enumerate(used) if not edges[k].trusted])


def _build_graph(
    poses: np.ndarray,
    edges: list[Edge],
    selected: list[int],
    anchors: list[int],
    config: PoseGraphConfig,
    loop_kernel: gtsam.noiseModel.mEstimator.Base | None = None,
) -> gtsam.NonlinearFactorGraph:
    """Factors in this order: prior on node 0, priors on ``anchors``, then the ``selected`` edges."""
    graph = gtsam.NonlinearFactorGraph()
    sigma = config.prior_sigma
    prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.full(6, sigma))
    for node in [0, *anchors]:
        graph.add(gtsam.PriorFactorPose3(node, gtsam.Pose3(poses[node]), prior_noise))
    for k in selected:
        edge = edges[k]
        graph.add(between_factor(edge, None if edge.trusted else loop_kernel))
    return graph


def _lm_params(config: PoseGraphConfig) -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(config.relative_error_tol)
    params.setAbsoluteErrorTol(0.0)
    return params


def _levenberg_marquardt(
    graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values, config: PoseGraphConfig
) -> tuple[gtsam.Values, int]:
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, _lm_params(config))
    values = optimizer.optimize()
    return values, int(optimizer.iterations())


def _initial_values(poses: np.ndarray) -> gtsam.Values:
    values = gtsam.Values()
    for k, T in enumerate(poses):
        values.insert(k, gtsam.Pose3(T))
    return values


def _values_to_poses(values: gtsam.Values, n: int) -> np.ndarray:
    return np.stack([values.atPose3(k).matrix() for k in range(n)])


# --------------------------------------------------------------------------------------------- checking


def _check_poses(initial_poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(initial_poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"initial_poses must be (N, 4, 4) with N >= 1, got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("initial_poses contain NaN or infinite values")
    return poses


def _check_edges(edges: list[Edge], n: int) -> None:
    """ValueError for an edge that joins a node to itself, leaves [0, n) or holds non-finite numbers."""
    for e in edges:
        where = f"{e.kind} edge ({e.i}, {e.j})"
        if e.i == e.j:
            raise ValueError(f"{where} connects a node to itself")
        if not (0 <= e.i < n and 0 <= e.j < n):
            raise ValueError(f"{where} refers to a node outside [0, {n})")
        if not (np.all(np.isfinite(e.T_i_j)) and np.all(np.isfinite(e.information))):
            raise ValueError(f"{where}: T_i_j and information must be finite")


def _anchor_nodes(n: int, edges: list[Edge], policy: str) -> list[int]:
    """First node of every component (over trusted edges) other than node 0's; raises with ``policy="error"``."""
    trusted = [(e.i, e.j) for e in edges if e.trusted]
    rows = np.array([a for a, _ in trusted], dtype=np.int64)
    cols = np.array([b for _, b in trusted], dtype=np.int64)
    adjacency = coo_matrix((np.ones(len(trusted)), (rows, cols)), shape=(n, n))
    _, labels = connected_components(adjacency, directed=False)
    firsts = np.unique(labels, return_index=True)[1]
    anchors = sorted(int(f) for f in firsts if labels[f] != labels[0])
    if anchors and policy == "error":
        lost = np.flatnonzero(labels != labels[0])
        shown = ", ".join(str(k) for k in lost[:10]) + (", ..." if len(lost) > 10 else "")
        raise ValueError(
            f"{len(lost)} of {n} nodes are not linked to node 0 by odometry or bridge edges (nodes {shown}); "
            "add bridge edges or set optimize.disconnected=anchor to keep their initial poses"
        )
    if anchors:
        logger.warning("pose graph has %d components; anchoring nodes %s at their initial poses", len(firsts), anchors)
    return anchors
