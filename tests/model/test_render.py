"""The point splatter: exact gradients (gradcheck) and a sane image of a fronto-parallel plane."""

from __future__ import annotations

import torch

from recon.model.render import splat


def _K(h: int, w: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.tensor([[[8.0, 0.0, (w - 1) / 2], [0.0, 8.0, (h - 1) / 2], [0.0, 0.0, 1.0]]], dtype=dtype)


def test_splat_gradcheck() -> None:
    torch.manual_seed(0)
    h, w, n = 6, 7, 12
    pts = torch.rand(1, n, 3, dtype=torch.float64)
    pts[..., :2] = (pts[..., :2] - 0.5) * 0.8
    pts[..., 2] = 1.0 + pts[..., 2] * 0.2
    cols = torch.rand(1, n, 2, dtype=torch.float64)
    valid = torch.ones(1, n, dtype=torch.bool)
    valid[0, 3] = False
    pts.requires_grad_(True)
    cols.requires_grad_(True)

    def f(p: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        img, depth, _ = splat(p, c, valid, _K(h, w, torch.float64), h, w, radius=1.5, depth_tau=0.05)
        return img, depth

    assert torch.autograd.gradcheck(f, (pts, cols), eps=1e-6, atol=1e-5)


def test_plane_renders_its_colour_and_depth() -> None:
    h, w = 12, 16
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    K = _K(h, w, torch.float32)
    z = torch.full((h * w,), 2.0)
    pts = torch.stack([(u.flatten() - K[0, 0, 2]) * z / 8.0, (v.flatten() - K[0, 1, 2]) * z / 8.0, z], -1)[None]
    cols = torch.full((1, h * w, 3), 0.25)
    img, depth, mask = splat(pts, cols, torch.ones(1, h * w, dtype=torch.bool), K, h, w)
    assert mask.all()
    assert torch.allclose(img, torch.full_like(img, 0.25), atol=1e-5)
    assert torch.allclose(depth, torch.full_like(depth, 2.0), atol=1e-5)
    # Nothing behind the camera or outside the image is drawn.
    img, depth, mask = splat(-pts, cols, torch.ones(1, h * w, dtype=torch.bool), K, h, w)
    assert not mask.any()
