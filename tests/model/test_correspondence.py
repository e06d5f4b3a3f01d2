"""Correspondences: every matching mode finds a known pixel shift; invalid pixels are never matched; the packed
top-2 is the exact one."""

from __future__ import annotations

import pytest
import torch

from recon.model.correspondence import _FIXED, _shortlist, _source, _target, _top2, find_correspondences


def _smooth_features(h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, 16, h // 4, w // 4, generator=g)
    x = torch.nn.functional.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
    x = x + 0.3 * torch.randn(1, 16, h, w, generator=g)  # keep single pixels distinct
    return torch.nn.functional.normalize(x, dim=1)


@pytest.mark.parametrize("mode", ["full", "coarse_to_fine", "random_grid"])
def test_matches_a_shifted_image(mode: str) -> None:
    # random_grid matches a stride-2 subgrid to the same subgrid: only even shifts are on it.
    h, w, shift = 32, 48, 2 if mode == "random_grid" else 3
    fa = _smooth_features(h, w)
    fb = torch.roll(fa, shifts=shift, dims=3)  # pixel (r, c) of a is pixel (r, c + 3) of b
    valid = torch.ones(1, h, w, dtype=torch.bool)
    valid[:, :, :shift] = False  # wrapped-around columns have no true match
    valid_a = torch.ones(1, h, w, dtype=torch.bool)
    valid_a[:, :, -shift:] = False
    corr = find_correspondences(
        fa, valid_a, fb, valid, k=100, mode=mode, coarse_factor=4, generator=torch.Generator().manual_seed(0)
    )
    expected_b = corr.idx_a + shift
    correct = (corr.idx_b == expected_b).float().mean()
    assert correct > 0.95
    assert (corr.weight >= 0).all() and (corr.weight <= 1).all()
    assert valid.flatten()[corr.idx_b[corr.weight > 0]].all()
    assert valid_a.flatten()[corr.idx_a[corr.weight > 0]].all()


def test_weights_are_differentiable() -> None:
    fa = _smooth_features(16, 16).requires_grad_(True)
    fb = torch.roll(fa.detach(), 1, dims=2)
    valid = torch.ones(1, 16, 16, dtype=torch.bool)
    corr = find_correspondences(fa, valid, fb, valid, k=40, mode="coarse_to_fine", coarse_factor=2)
    corr.weight.sum().backward()
    assert fa.grad is not None and torch.isfinite(fa.grad).all() and fa.grad.abs().sum() > 0


def test_too_few_valid_points_gives_zero_weights() -> None:
    fa = _smooth_features(16, 16)
    valid = torch.zeros(1, 16, 16, dtype=torch.bool)
    valid[0, 0, :5] = True
    corr = find_correspondences(fa, valid, fa, valid, k=40, mode="full")
    assert int((corr.weight > 0).sum()) <= 10


@pytest.mark.parametrize("n", [1, 2, 64, 256, 300])
def test_the_two_nearest_are_the_exact_two_largest_similarities(n: int) -> None:
    """Through the scaled and offset matmul (``_source``, ``_target``) into ``_top2``: the two most similar valid
    targets (invalid ones only where fewer are valid), as float64 cosines rank them."""
    g = torch.Generator().manual_seed(n)
    src = torch.nn.functional.normalize(torch.randn(50, 8, generator=g), dim=1)
    dst = torch.nn.functional.normalize(torch.randn(n, 8, generator=g), dim=1)
    valid = torch.rand(n, generator=g) > 0.3
    ranked = src.double() @ dst.double().T - 4.0 * (~valid).double()
    top3 = ranked.topk(min(3, n), dim=-1).values
    assert (top3[:, :-1] - top3[:, 1:]).min() > 1e-5 if n > 2 else True  # no near-ties to break
    expected = ranked.topk(min(2, n), dim=-1).indices
    sim = _source(src[None], _FIXED) @ _target(dst[None], valid[None]).transpose(1, 2)
    got = _top2(sim)[0]
    assert got.shape == (50, 2)
    assert torch.equal(got[..., : expected.shape[-1]], expected)
    if n == 1:
        assert torch.equal(got[..., 1], got[..., 0])


def test_the_shortlist_is_the_most_similar_cells_with_depth() -> None:
    """``_shortlist`` over the bits of the similarities offset by 1 picks the cells float cosines rank highest, and
    never a cell without depth while enough cells have it."""
    g = torch.Generator().manual_seed(0)
    src = torch.nn.functional.normalize(torch.randn(1, 40, 8, generator=g), dim=-1)
    dst = torch.nn.functional.normalize(torch.randn(1, 64, 8, generator=g), dim=-1)
    valid = torch.rand(1, 64, generator=g) > 0.3
    cosine = src @ dst.transpose(1, 2)
    expected = (cosine - 4.0 * (~valid[:, None, :]).float()).topk(8, dim=2).indices
    got = _shortlist(_source(src) @ _target(dst, valid, 1.0).transpose(1, 2), 8)
    assert torch.equal(got.sort(-1).values, expected.sort(-1).values)
    assert bool(valid[0][got].all())
