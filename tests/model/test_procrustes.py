"""Weighted Procrustes: exact recovery, reflections, robustness of the randomized and RANSAC variants."""

from __future__ import annotations

import numpy as np
import torch

from recon.geometry import make_pose, so3_exp
from recon.model.procrustes import (
    randomized_procrustes,
    ransac_procrustes,
    refit_inliers,
    second_motion,
    transform,
    weighted_procrustes,
)


def _pose(seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(make_pose(so3_exp(rng.normal(size=3) * 0.5), rng.normal(size=3)))


def _translation_error(T_est: torch.Tensor, T: torch.Tensor) -> float:
    return float(torch.linalg.norm(T_est[0, :3, 3] - T[:3, 3]))


def test_recovers_known_transform_exactly() -> None:
    torch.manual_seed(0)
    T = _pose(1)
    x_b = torch.randn(2, 50, 3, dtype=torch.float64)
    x_a = transform(T, x_b)
    w = torch.rand(2, 50, dtype=torch.float64) + 0.1
    est = weighted_procrustes(x_a, x_b, w)
    assert est.dtype == torch.float64
    assert torch.allclose(est, T.expand(2, 4, 4), atol=1e-10)


def test_weights_select_the_fitted_subset() -> None:
    torch.manual_seed(0)
    T = _pose(2)
    x_b = torch.randn(1, 40, 3, dtype=torch.float64)
    x_a = transform(T, x_b)
    x_a[0, 20:] += torch.randn(20, 3, dtype=torch.float64)  # corrupted half with zero weight
    w = torch.cat([torch.ones(20), torch.zeros(20)]).double()[None]
    assert torch.allclose(weighted_procrustes(x_a, x_b, w)[0], T, atol=1e-10)


def test_reflection_gives_a_proper_rotation() -> None:
    # b is a mirror image of a (z flipped) of near-planar points: the best orthogonal map is the
    # reflection; the reflection-safe fit must return det(R) = +1 (here close to the identity).
    torch.manual_seed(0)
    x_a = torch.randn(1, 60, 3, dtype=torch.float64) * torch.tensor([1.0, 1.0, 0.01], dtype=torch.float64)
    x_b = x_a * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    R = weighted_procrustes(x_a, x_b, torch.ones(1, 60, dtype=torch.float64))[0, :3, :3]
    assert torch.det(R) > 0.999
    assert torch.allclose(R, torch.eye(3, dtype=torch.float64), atol=0.05)


def test_randomized_subsets_survive_40_percent_outliers() -> None:
    gen = torch.Generator().manual_seed(0)
    T = _pose(3)
    k = 400
    x_b = torch.randn(1, k, 3, generator=gen, dtype=torch.float64) + torch.tensor([0, 0, 3.0], dtype=torch.float64)
    x_a = transform(T, x_b) + 0.002 * torch.randn(1, k, 3, generator=gen, dtype=torch.float64)
    bad = torch.randperm(k, generator=gen)[: int(0.4 * k)]
    x_a[0, bad] = torch.randn(len(bad), 3, generator=gen, dtype=torch.float64) * 2.0
    w = torch.ones(1, k, dtype=torch.float64)
    plain = weighted_procrustes(x_a, x_b, w)
    robust = randomized_procrustes(x_a, x_b, w, subsets=100, subset_size=8, generator=gen)
    assert _translation_error(plain, T) > 0.1  # the plain fit is pulled off by the outliers
    assert _translation_error(robust, T) < 0.05


def _noisy_with_outliers(seed: int, k: int = 400, noise: float = 0.005, outliers: float = 0.4):
    gen = torch.Generator().manual_seed(seed)
    T = _pose(seed)
    x_b = torch.randn(1, k, 3, generator=gen, dtype=torch.float64) + torch.tensor([0, 0, 3.0], dtype=torch.float64)
    x_a = transform(T, x_b) + noise * torch.randn(1, k, 3, generator=gen, dtype=torch.float64)
    bad = torch.randperm(k, generator=gen)[: int(outliers * k)]
    x_a[0, bad] = torch.randn(len(bad), 3, generator=gen, dtype=torch.float64) * 2.0
    return T, x_a, x_b, gen


def test_inlier_refit_beats_the_best_subset_fit() -> None:
    T, x_a, x_b, gen = _noisy_with_outliers(4)
    w = torch.ones(1, x_a.shape[1], dtype=torch.float64)
    subset = randomized_procrustes(x_a, x_b, w, subsets=100, subset_size=8, generator=gen)
    refit = refit_inliers(subset, x_a, x_b, w, threshold=0.1)
    # 8 noisy points fix the pose to centimetres; all 240 inliers to millimetres.
    assert _translation_error(refit, T) < 0.5 * _translation_error(subset, T)
    assert _translation_error(refit, T) < 0.003


def test_inlier_refit_keeps_the_pose_without_enough_inliers() -> None:
    T, x_a, x_b, _ = _noisy_with_outliers(5)
    far = T.clone()[None]
    far[0, :3, 3] += 5.0  # no correspondence within the threshold of this pose
    w = torch.ones(1, x_a.shape[1], dtype=torch.float64)
    assert torch.equal(refit_inliers(far, x_a, x_b, w, threshold=0.1), far)


def test_ransac_finds_the_pose_where_every_random_subset_holds_outliers() -> None:
    # 80% wrong correspondences (a wide baseline's share): every subset of 80 is mostly outliers, a sample of 3
    # is clean one time in 125, so 500 samples find the pose.
    T, x_a, x_b, gen = _noisy_with_outliers(6, outliers=0.8)
    w = torch.ones(1, x_a.shape[1], dtype=torch.float64)
    subsets = randomized_procrustes(x_a, x_b, w, subsets=100, subset_size=80, generator=gen)
    ransac = ransac_procrustes(x_a, x_b, w, hypotheses=500, threshold=0.05, generator=gen)
    assert _translation_error(subsets, T) > 0.2
    assert _translation_error(refit_inliers(ransac, x_a, x_b, w, threshold=0.1), T) < 0.01


def test_ransac_draws_by_weight_and_counts_weighted_support() -> None:
    # Most correspondences agree on another pose but weigh nothing: counted unweighted, the decoy would win.
    T, x_a, x_b, gen = _noisy_with_outliers(7, outliers=0.0)
    x_a[0, 150:] = transform(_pose(8), x_b[0, 150:])
    w = torch.cat([torch.full((150,), 0.2), torch.zeros(250)]).double()[None]
    est = ransac_procrustes(x_a, x_b, w, hypotheses=50, threshold=0.05, generator=gen)
    assert _translation_error(est, T) < 0.05


def test_ransac_keeps_a_finite_pose_with_fewer_than_three_weights() -> None:
    _, x_a, x_b, gen = _noisy_with_outliers(9)
    w = torch.zeros(2, x_a.shape[1], dtype=torch.float64)
    w[0, :2] = 1.0
    est = ransac_procrustes(x_a.expand(2, -1, -1), x_b.expand(2, -1, -1), w, hypotheses=20, generator=gen)
    assert est.shape == (2, 4, 4)
    assert torch.isfinite(est).all()


def test_second_motion_finds_the_room_behind_a_walker_that_holds_most_matches() -> None:
    """60% of the correspondences move with a walker, 30% with the room, 10% are wrong: RANSAC's pose is the walker's,
    and the second motion among what it leaves out is the room's. With only scattered wrong matches left, none."""
    torch.manual_seed(0)
    walker, room = _pose(11), _pose(12)
    x_b = torch.randn(400, 3, dtype=torch.float64)
    x_a = torch.cat(
        [transform(walker, x_b[:240]), transform(room, x_b[240:360]), torch.randn(40, 3, dtype=torch.float64)]
    )
    x_a = x_a + 0.003 * torch.randn_like(x_a)
    w = torch.rand(400, dtype=torch.float64) + 0.1
    first = ransac_procrustes(x_a[None], x_b[None], w[None], generator=torch.Generator().manual_seed(0))[0]
    assert _translation_error(first[None], walker) < 0.01
    fit = (0.05, 500, 0.1, torch.Generator().manual_seed(0))
    other = second_motion(x_a, x_b, w, first, *fit)
    assert other is not None and _translation_error(other[None], room) < 0.01
    alone = torch.cat([transform(walker, x_b[:360]), torch.randn(40, 3, dtype=torch.float64)])
    assert second_motion(alone, x_b, w, first, *fit) is None
