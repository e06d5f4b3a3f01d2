"""A differentiable point splatter in pure PyTorch (PyTorch3D cannot be installed here).

Each point is splatted onto the pixels within ``radius`` of its projection with an alpha that
falls off as a Gaussian (sigma = radius / 2, shifted so that it reaches 0 at the radius: the
image is continuous in the point positions). Occlusion is a soft z-buffer: weights
``alpha * exp(-(z - z_min) / tau)`` with z_min the nearest point at the pixel, then a normalised
weighted sum of colour and depth. z_min is detached: it cancels between numerator and denominator
of the normalised sum, so it only keeps the exponentials in range and the gradient stays exact.

Deviation from the paper's PyTorch3D renderer: no cap of 16 points per pixel (the soft z-buffer
already suppresses points behind the surface). Invalid points are given zero weight and sent to a
spare "dump" pixel instead of being removed by boolean indexing (1.7x faster here, fixed shapes).
"""

from __future__ import annotations

import math

import torch

_Z_NEAR = 1e-3  # metres: points closer than this (or behind the camera) are not rendered


def splat(
    points: torch.Tensor,
    values: torch.Tensor,
    valid: torch.Tensor,
    K: torch.Tensor,
    height: int,
    width: int,
    radius: float = 2.0,
    depth_tau: float = 0.05,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render points into a camera.

    points: (B, N, 3) in the rendering camera's frame, metres. values: (B, N, C) per-point values
    (e.g. RGB in [0, 1]). valid: (B, N) bool. K: (B, 3, 3) intrinsics of the rendering camera at
    (height, width). Returns the rendered values (B, C, H, W), depth (B, H, W) metres, and the
    validity mask (B, H, W) bool (some point covers the pixel). Differentiable w.r.t. points and values.
    """
    B, N, _ = points.shape
    C = values.shape[-1]
    dtype = points.dtype
    z = points[..., 2]
    z_safe = torch.where(z > _Z_NEAR, z, torch.full_like(z, 1.0))
    u = K[:, None, 0, 0] * points[..., 0] / z_safe + K[:, None, 0, 2]  # (B, N)
    v = K[:, None, 1, 1] * points[..., 1] / z_safe + K[:, None, 1, 2]
    r = int(math.ceil(radius))
    offs = torch.arange(-r, r + 1, device=points.device, dtype=dtype)
    oy, ox = torch.meshgrid(offs, offs, indexing="ij")
    oy, ox = oy.flatten(), ox.flatten()  # (P,)
    pu = torch.round(u.detach()).unsqueeze(-1) + ox  # (B, N, P) pixel columns
    pv = torch.round(v.detach()).unsqueeze(-1) + oy
    d2 = (pu - u.unsqueeze(-1)).square() + (pv - v.unsqueeze(-1)).square()
    sigma2 = (radius / 2.0) ** 2
    alpha = torch.exp(-d2 / (2 * sigma2)) - math.exp(-(radius**2) / (2 * sigma2))
    inside = (pu >= 0) & (pu <= width - 1) & (pv >= 0) & (pv <= height - 1) & (d2 < radius**2)
    ok = inside & (valid & (z > _Z_NEAR)).unsqueeze(-1)
    alpha = torch.where(ok, alpha, torch.zeros_like(alpha))
    dump = height * width
    pix = torch.where(ok, pv * width + pu, torch.full_like(pu, dump)).long()  # (B, N, P)
    pix = (pix + torch.arange(B, device=points.device).view(B, 1, 1) * (dump + 1)).flatten()

    zp = z.unsqueeze(-1).expand_as(alpha)
    with torch.no_grad():
        z_key = torch.where(ok, zp, torch.full_like(zp, float("inf"))).flatten()
        z_min = torch.full((B * (dump + 1),), float("inf"), dtype=dtype, device=points.device)
        z_min = z_min.scatter_reduce(0, pix, z_key, reduce="amin")[pix].view_as(alpha)
        z_min = torch.where(ok, z_min, zp.detach())
    weight = alpha * torch.exp(-(zp - z_min) / depth_tau)  # (B, N, P)

    vals = torch.cat([values, z.unsqueeze(-1)], -1)  # (B, N, C + 1)
    contrib = torch.cat([weight.unsqueeze(-1) * vals.unsqueeze(2), weight.unsqueeze(-1), alpha.unsqueeze(-1)], -1)
    acc = torch.zeros(B * (dump + 1), C + 3, dtype=dtype, device=points.device)
    acc = acc.index_add(0, pix, contrib.reshape(-1, C + 3)).view(B, dump + 1, C + 3)[:, :dump]
    denom = acc[..., C + 1 : C + 2].clamp_min(1e-8)
    out = acc[..., : C + 1] / denom
    mask = acc[..., C + 2].detach() > 1e-3
    image = out[..., :C].transpose(1, 2).reshape(B, C, height, width)
    depth = out[..., C].reshape(B, height, width)
    return image, depth, mask.reshape(B, height, width)
