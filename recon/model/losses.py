"""The training losses (Sec. 3.5): L1 photometric + L1 depth on valid pixels + weighted residual.

Deviation, off by default (``train.min_agreement``): pairs whose alignment is wrong can be left out of a
batch's losses, judged by the same renders (their depth agreement), so that wide and rolled training pairs teach only
where the model already aligns them.

Rendering follows Sec. 3.4: each view is rendered from the *other* view's point cloud moved by the
estimated pose (``render_mode='other'``), never from the joint cloud, which the paper's ablation shows
lets a wrong alignment still render well; ``'joint'`` is kept as that ablation.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from recon.config import ModelConfig
from recon.model.network import RegistrationOutput
from recon.model.procrustes import transform
from recon.model.render import splat

_AGREE_M, _AGREE_REL = 0.04, 0.03  # depth agreement within max(4 cm, 3 %): the geometric check's defaults


@dataclass
class Losses:
    """Scalar losses of a batch: total (for backward), rgb (L1 on [0, 1]), depth (L1, m), corr (m^2), and the share
    of its pairs that counted (``min_agreement``; 1 with it off)."""

    total: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor
    corr: torch.Tensor
    counted: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("total", "rgb", "depth", "corr", "counted")}


def _masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |pred - target| over the pixels in ``mask``; pred/target (B, C, H, W), mask (B, H, W)."""
    m = mask.unsqueeze(1).to(pred.dtype)
    count = (m.sum() * pred.shape[1]).clamp_min(1.0)
    return ((pred - target).abs() * m).sum() / count


def render_losses(
    out: RegistrationOutput,
    rgb_a: torch.Tensor,
    depth_a: torch.Tensor,
    K_a: torch.Tensor,
    rgb_b: torch.Tensor,
    depth_b: torch.Tensor,
    K_b: torch.Tensor,
    config: ModelConfig,
    min_agreement: float = 0.0,
) -> Losses:
    """Render a from b's cloud (moved by T_a_b) and b from a's (moved by T_b_a), compare with the inputs.

    rgb_*: (B, 3, H, W) in [0, 1]; depth_*: (B, H, W) metres. Losses count only pixels that the
    render covers and where the input has depth (the photometric loss needs only coverage), and with
    ``min_agreement`` > 0 only the pairs whose two renders agree with the recorded depth on that share of them.
    """
    B, _, H, W = rgb_a.shape
    T_a_b = out.T_a_b.float()
    R, t = T_a_b[:, :3, :3], T_a_b[:, :3, 3]
    T_b_a = torch.cat([torch.cat([R.transpose(1, 2), -(R.transpose(1, 2) @ t.unsqueeze(-1))], 2), T_a_b[:, 3:]], 1)
    col_a = rgb_a.flatten(2).transpose(1, 2)  # (B, N, 3)
    col_b = rgb_b.flatten(2).transpose(1, 2)
    b_in_a, a_in_b = transform(T_a_b, out.xyz_b), transform(T_b_a, out.xyz_a)
    if config.render_mode == "joint":
        pts_a, cols_a, val_a = (
            torch.cat([out.xyz_a, b_in_a], 1),
            torch.cat([col_a, col_b], 1),
            torch.cat([out.valid_a, out.valid_b], 1),
        )
        pts_b, cols_b, val_b = (
            torch.cat([a_in_b, out.xyz_b], 1),
            torch.cat([col_a, col_b], 1),
            torch.cat([out.valid_a, out.valid_b], 1),
        )
    elif config.render_mode == "other":
        pts_a, cols_a, val_a = b_in_a, col_b, out.valid_b
        pts_b, cols_b, val_b = a_in_b, col_a, out.valid_a
    else:
        raise ValueError(f"unknown render_mode {config.render_mode!r} (other or joint)")
    # Both renders in one call: the two cameras are just two more batch elements.
    img, dep, mask = splat(
        torch.cat([pts_a, pts_b]),
        torch.cat([cols_a, cols_b]),
        torch.cat([val_a, val_b]),
        torch.cat([K_a, K_b]).to(pts_a.dtype),
        H,
        W,
        config.render_radius,
        config.render_depth_tau,
    )
    target_rgb = torch.cat([rgb_a, rgb_b])
    target_depth = torch.cat([depth_a, depth_b])
    counted = torch.ones(B, dtype=torch.bool, device=mask.device)
    if min_agreement > 0:
        counted = _aligned(dep, target_depth, mask) >= min_agreement
        mask = mask & counted.repeat(2).view(-1, 1, 1)
    loss_rgb = _masked_l1(img, target_rgb, mask)
    loss_depth = _masked_l1(dep.unsqueeze(1), target_depth.unsqueeze(1), mask & (target_depth > 0))
    weight = counted.to(out.corr_residual.dtype)
    loss_corr = ((out.corr_residual * weight).sum() / weight.sum().clamp_min(1.0)).float()
    total = config.loss_rgb * loss_rgb + config.loss_depth * loss_depth + config.loss_corr * loss_corr
    return Losses(total, loss_rgb, loss_depth, loss_corr, counted.float().mean())


@torch.no_grad()
def _aligned(dep: torch.Tensor, target_depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B,) the lesser of each pair's two shares of rendered pixels with recorded depth that agree with it.

    dep, target_depth, mask: (2B, H, W), pair k's renders at k and B + k. A wrong pose renders the other view's
    surfaces where this view saw different ones: its losses then teach matches the views do not share.
    """
    both = mask & (target_depth > 0)
    agree = both & ((dep - target_depth).abs() <= torch.clamp(_AGREE_REL * target_depth, min=_AGREE_M))
    share = agree.flatten(1).sum(1) / both.flatten(1).sum(1).clamp_min(1)
    return share.view(2, -1).min(0).values
