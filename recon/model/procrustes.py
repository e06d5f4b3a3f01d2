"""Weighted Procrustes (weighted Kabsch) in float64, randomized over correspondence subsets.

Conventions: ``x_a`` (..., K, 3) and ``x_b`` (..., K, 3) are corresponding points in cameras a and b,
metres; the returned ``T_a_b`` (..., 4, 4) float64 maps points of b into a: x_a ~ R x_b + t.
"""

from __future__ import annotations

import torch

_EPS = 1e-12


def weighted_procrustes(x_a: torch.Tensor, x_b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Rigid ``T_a_b`` minimising sum_i w_i |x_a_i - (R x_b_i + t)|^2, differentiable.

    x_a, x_b: (..., K, 3); w: (..., K) >= 0. Computed in float64 (the 3x3 SVD's gradient is
    ill-conditioned in float32). Reflection-safe: when the best orthogonal fit is a reflection,
    the last singular direction is flipped so that det(R) = +1.

    Deviation from the original code, which applies the weights to both point sets (weights
    squared): this is the paper's Eq. 3 as written, each residual weighted once.
    """
    x_a, x_b, w = x_a.double(), x_b.double(), w.double()
    w_sum = w.sum(-1, keepdim=True).clamp_min(_EPS)
    wn = (w / w_sum).unsqueeze(-1)  # (..., K, 1)
    mu_a = (wn * x_a).sum(-2, keepdim=True)
    mu_b = (wn * x_b).sum(-2, keepdim=True)
    cov = ((x_b - mu_b) * wn).transpose(-1, -2) @ (x_a - mu_a)  # (..., 3, 3) = sum w (b)(a)^T
    U, _, Vh = torch.linalg.svd(cov)
    V = Vh.transpose(-1, -2)
    d = torch.sign(torch.det(V @ U.transpose(-1, -2)))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = V @ D @ U.transpose(-1, -2)
    t = mu_a.squeeze(-2) - (R @ mu_b.transpose(-1, -2)).squeeze(-1)
    return make_transform(R, t)


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) from R (..., 3, 3) and t (..., 3), keeping autograd."""
    top = torch.cat([R, t.unsqueeze(-1)], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


def transform(T: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Apply T (..., 4, 4) to points x (..., K, 3)."""
    return x @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def weighted_residual(T_a_b: torch.Tensor, x_a: torch.Tensor, x_b: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """The paper's Eq. 4, |M|^-1 sum_i w_i |x_a_i - T x_b_i|^2 (m^2): T (..., 4, 4), x (..., K, 3), w (..., K)."""
    r2 = (x_a.to(T_a_b.dtype) - transform(T_a_b, x_b.to(T_a_b.dtype))).square().sum(-1)
    return (w.to(T_a_b.dtype) * r2).mean(-1)


def _rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B, S, n, 3) points of x (B, K, 3) at idx (B, S, n): S samples of n correspondences each."""
    return torch.gather(x.unsqueeze(1).expand(-1, idx.shape[1], -1, -1), 2, idx.unsqueeze(-1).expand(-1, -1, -1, 3))


def randomized_procrustes(
    x_a: torch.Tensor,
    x_b: torch.Tensor,
    w: torch.Tensor,
    subsets: int = 10,
    subset_size: int = 80,
    randomized: bool = True,
    generator: torch.Generator | None = None,
    selection: str = "distance",
) -> torch.Tensor:
    """``T_a_b`` (B, 4, 4) float64 by the paper's randomized optimisation.

    x_a, x_b: (B, K, 3) metres; w: (B, K). Fits ``subsets`` random subsets of ``subset_size``
    correspondences each (in parallel) and keeps, per batch element, the fit with the lowest
    weighted residual over all K (not an inlier count: no threshold). ``randomized`` False is the
    paper's ablation: one fit on all K. The choice is not differentiable; the kept fit is.

    ``selection``: ``squared`` scores a candidate by the paper's Eq. 4 (weighted squared residual);
    ``distance`` by the weighted mean residual distance (no square). Deviation, measured: with the
    squared score the winner is always the candidate nearest the plain least-squares fit (which
    minimises that very score), so planted 40% outliers with similar weights pull it off; the
    distance score keeps the no-threshold spirit and picks the outlier-free subset.
    """
    if not randomized or subset_size >= x_a.shape[1]:
        return weighted_procrustes(x_a, x_b, w)
    B, K, _ = x_a.shape
    # The subset_size smallest of K random numbers: a random subset (``topk``, the first of an ``argsort``, 3x faster).
    keys = torch.rand(B, subsets, K, generator=generator, device="cpu")
    idx = keys.topk(subset_size, dim=-1, largest=False).indices.to(x_a.device)
    sa, sb = _rows(x_a, idx), _rows(x_b, idx)
    sw = torch.gather(w.unsqueeze(1).expand(-1, subsets, -1), 2, idx)
    candidates = weighted_procrustes(sa, sb, sw)  # (B, t, 4, 4)
    with torch.no_grad():
        if selection == "squared":
            err = weighted_residual(candidates, x_a.unsqueeze(1), x_b.unsqueeze(1), w.unsqueeze(1))  # (B, t)
        elif selection == "distance":
            r = (x_a.unsqueeze(1).double() - transform(candidates, x_b.unsqueeze(1).double())).norm(dim=-1)
            err = (w.unsqueeze(1).double() * r).mean(-1)
        else:
            raise ValueError(f"unknown subset selection {selection!r} (squared or distance)")
        # A subset whose weights are all zero fits nothing: never pick it.
        err = torch.where(sw.sum(-1) > 0, err, torch.full_like(err, float("inf")))
        best = err.argmin(1)
    return candidates[torch.arange(B, device=x_a.device), best]


def ransac_procrustes(
    x_a: torch.Tensor,
    x_b: torch.Tensor,
    w: torch.Tensor,
    hypotheses: int = 500,
    threshold: float = 0.05,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``T_a_b`` (B, 4, 4) float64 by RANSAC over the weighted correspondences.

    x_a, x_b: (B, K, 3) metres; w: (B, K) >= 0. Fits ``hypotheses`` minimal samples of 3 correspondences each,
    drawn in proportion to their weights (in parallel), and keeps, per batch element, the fit whose correspondences
    within ``threshold`` metres weigh most: the pose's confidence (``recon.pairwise.learned``) is that same weight
    share. Not differentiable (inference only).

    Deviation from the paper, whose test-time pose is the best of t random subsets of 80 (``randomized_procrustes``):
    with an inlier share p a subset of 80 is clean with probability p^80, so where many correspondences are wrong (wide
    baselines) every subset's fit is pulled off and the threshold-free subset score cannot tell them apart; a minimal
    sample is clean with p^3 (500 samples hold one with 99% probability down to p = 0.21). Measured in
    pipelines/pairwise/README.md ("RANSAC at inference").
    """
    B, K, _ = x_a.shape
    with torch.no_grad():
        # Indices by inverting the weights' CDF (with replacement: a repeated index makes a degenerate fit that finds
        # little support; 50x faster than ``multinomial`` without replacement); the floor keeps zero weights drawable.
        cdf = torch.cumsum(w.detach().float().clamp_min(0).cpu() + 1e-12, -1)
        u = torch.rand(B, hypotheses * 3, generator=generator) * cdf[:, -1:]
        idx = torch.searchsorted(cdf, u).clamp_max(K - 1).view(B, hypotheses, 3).to(x_a.device)
        sa, sb = _rows(x_a, idx), _rows(x_b, idx)
        candidates = weighted_procrustes(sa, sb, torch.ones(sa.shape[:-1], dtype=torch.float64, device=x_a.device))
        support = _support(candidates, x_a, x_b, w, threshold)
    return candidates[torch.arange(B, device=x_a.device), support.argmax(1)]


SECOND_MOTION_SHARE = 0.1
"""A second motion counts where the correspondences a pose leaves out hold this share of the weight and their own
fit explains as much of it (wrong matches scattered over the view seldom agree on one rigid motion)."""


def second_motion(
    x_a: torch.Tensor,
    x_b: torch.Tensor,
    w: torch.Tensor,
    T_a_b: torch.Tensor,
    threshold: float,
    hypotheses: int,
    refit_threshold: float,
    generator: torch.Generator | None = None,
) -> torch.Tensor | None:
    """(4, 4) float64 ``T_a_b`` of a second rigid motion among one pair's correspondences, or None where there is none.

    x_a, x_b: (K, 3) metres; w: (K,) >= 0; T_a_b: (4, 4), the first pose. RANSAC (``ransac_procrustes``) over the
    correspondences ``T_a_b`` puts beyond ``threshold`` metres, kept where they and the fit's support among them hold
    ``SECOND_MOTION_SHARE`` of the weight, then refit on every correspondence it explains (``refit_inliers``, as the
    first pose). Where a person walking through the view holds most of the correspondences, the first pose follows
    them and this one is the room's; which is right, the correspondences cannot tell (``recon.pairwise.learned``
    asks the depth).
    """
    with torch.no_grad():
        a, b, w = x_a.double()[None], x_b.double()[None], w.double()[None]
        rest = w * ((a - transform(T_a_b.double(), b)).norm(dim=-1) >= threshold)
        enough = SECOND_MOTION_SHARE * float(w.sum())
        if enough <= 0 or float(rest.sum()) < enough:
            return None
        T = ransac_procrustes(a, b, rest, hypotheses, threshold, generator)
        if float(_support(T[:, None], a, b, rest, threshold)[0, 0]) < enough:
            return None
        if refit_threshold > 0:
            T = refit_inliers(T, a, b, w, refit_threshold)
    return T[0]


def _support(
    candidates: torch.Tensor, x_a: torch.Tensor, x_b: torch.Tensor, w: torch.Tensor, threshold: float
) -> torch.Tensor:
    """(B, H) weight of the correspondences each of the candidates (B, H, 4, 4) puts within ``threshold`` metres.

    |x_a - R x_b - t|^2 = |x_a|^2 + |x_b|^2 + |t|^2 + 2 (R^T t).x_b - 2 x_a.t - 2 vec(x_a x_b^T).vec(R) is linear in
    17 numbers per correspondence and per candidate: one (K, 17) x (17, H) matmul, not H moved copies of the points.
    """
    a, b = x_a.double(), x_b.double()
    R, t = candidates[..., :3, :3], candidates[..., :3, 3]
    per_point = torch.cat(
        [
            (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2),
            b,
            a,
            torch.ones_like(a[..., :1]),
            (a * a + b * b).sum(-1, True),
        ],
        -1,
    )  # (B, K, 17)
    Rt_t = (R.transpose(-1, -2) @ t.unsqueeze(-1)).squeeze(-1)
    per_candidate = torch.cat(
        [-2 * R.flatten(-2), 2 * Rt_t, -2 * t, (t * t).sum(-1, True), torch.ones_like(t[..., :1])], -1
    )  # (B, H, 17)
    near = per_point @ per_candidate.transpose(-1, -2) < threshold**2  # (B, K, H)
    return (w.double().unsqueeze(1) @ near.double()).squeeze(1)


def refit_inliers(
    T_a_b: torch.Tensor,
    x_a: torch.Tensor,
    x_b: torch.Tensor,
    w: torch.Tensor,
    threshold: float,
    iterations: int = 3,
    min_inliers: int = 6,
) -> torch.Tensor:
    """Refit ``T_a_b`` (B, 4, 4) float64 by weighted Procrustes on the correspondences it explains.

    x_a, x_b: (B, K, 3) metres; w: (B, K). Iteration i keeps the correspondences whose residual
    |x_a - T x_b| is under ``threshold / 2**i`` metres and fits all of them (weights unchanged): the
    first pass catches the inliers of a roughly right pose, the later ones drop the borderline
    outliers. A batch element with fewer than ``min_inliers`` keeps its pose. The inlier choice is not
    differentiable; the refit is.

    Not in the paper, whose pose is the best subset's fit (80 of the k = 400 correspondences). The
    same step on SIFT + RANSAC (least squares on RANSAC's inliers) is what makes that baseline strong;
    measured in pipelines/pairwise/README.md.
    """
    T_a_b = T_a_b.double()
    for i in range(iterations):
        with torch.no_grad():
            r = (x_a.double() - transform(T_a_b, x_b.double())).norm(dim=-1)
            inlier = (r < threshold / 2**i) & (w > 0)
            enough = inlier.sum(-1) >= min_inliers
        refit = weighted_procrustes(x_a, x_b, w * inlier.to(w.dtype))
        T_a_b = torch.where(enough[:, None, None], refit, T_a_b)
    return T_a_b
