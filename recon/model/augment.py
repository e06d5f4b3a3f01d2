"""Training augmentations that real recordings need: in-plane camera roll, brightness / contrast, blur.

A roll about the principal point is an exact camera roll (a rotation about the optical axis): the image is
resampled in normalised camera coordinates ((u - cx) / fx, (v - cy) / fy), so it holds for fx != fy too, and depth
(the z coordinate) does not change. Rolled views therefore still obey the paper's geometry and its losses; a
pose evaluated against ground truth composes the roll (``roll_pose``). Photometric changes are for the model's
input only: the losses compare the views as recorded.

Pixel centres are at integer coordinates (``recon.geometry.pixel_grid``), hence ``align_corners=True``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.nn import functional

from recon.types import Frame

__all__ = ["blur", "jitter_photometric", "roll_frame", "roll_pose", "roll_views"]


def roll_pose(angle_deg: float) -> np.ndarray:
    """(4, 4) ``T_cam_rolled``: points of the view rolled by ``angle_deg`` (counter-clockwise in the image) into
    the camera's own frame. A rolled frame's camera-to-world pose is ``T_world_cam @ roll_pose(angle)``."""
    a = math.radians(angle_deg)
    T = np.eye(4)
    T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return T


def roll_views(
    rgb: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, angles_deg: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Views rolled about their principal points: colour bilinear, depth nearest, zeros outside the image.

    rgb: (B, 3, H, W); depth: (B, H, W) metres; K: (B, 3, 3); angles_deg: (B,) counter-clockwise in the image.
    Returns (rgb, depth) of the same shapes; the intrinsics are unchanged.
    """
    B, _, H, W = rgb.shape
    a = torch.deg2rad(angles_deg.to(torch.float32))
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float32, device=rgb.device),
        torch.arange(W, dtype=torch.float32, device=rgb.device),
        indexing="ij",
    )
    fx, fy, cx, cy = (K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2])
    fx, fy, cx, cy = (x.to(torch.float32).view(B, 1, 1) for x in (fx, fy, cx, cy))
    x, y = (u - cx) / fx, (v - cy) / fy  # (B, H, W) normalised coordinates of each output pixel
    c, s = torch.cos(a).view(B, 1, 1), torch.sin(a).view(B, 1, 1)
    # A pixel of the rolled view shows the source at the inverse rotation of its normalised coordinates.
    xs, ys = c * x - s * y, s * x + c * y
    grid = torch.stack([2 * (cx + fx * xs) / (W - 1) - 1, 2 * (cy + fy * ys) / (H - 1) - 1], dim=-1)
    rolled_rgb = functional.grid_sample(
        rgb, grid.to(rgb.dtype), mode="bilinear", padding_mode="zeros", align_corners=True
    )
    rolled_depth = functional.grid_sample(
        depth.unsqueeze(1), grid.to(depth.dtype), mode="nearest", padding_mode="zeros", align_corners=True
    )
    return rolled_rgb, rolled_depth[:, 0]


def roll_frame(frame: Frame, angle_deg: float) -> Frame:
    """``frame`` rolled by ``angle_deg`` about its principal point, with its ground-truth pose (if any) composed."""
    K = torch.from_numpy(frame.intrinsics.K.astype(np.float32))[None]
    rgb = torch.from_numpy(np.ascontiguousarray(frame.color)).permute(2, 0, 1)[None].float()
    depth = torch.from_numpy(np.ascontiguousarray(frame.depth, dtype=np.float32))[None]
    rolled_rgb, rolled_depth = roll_views(rgb, depth, K, torch.tensor([float(angle_deg)]))
    color = rolled_rgb[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()
    pose = frame.T_world_cam @ roll_pose(angle_deg) if frame.T_world_cam is not None else None
    return Frame(frame.index, frame.timestamp, color, rolled_depth[0].numpy(), frame.intrinsics, pose)


def jitter_photometric(rgb: torch.Tensor, strength: float, generator: torch.Generator) -> torch.Tensor:
    """Per-view brightness and contrast: ``(rgb - mean) * c + mean * b``, b and c uniform in [1 - s, 1 + s].

    rgb: (B, 3, H, W) in [0, 1]; returns the same shape, clipped to [0, 1].
    """
    B = rgb.shape[0]
    b = 1 + strength * (2 * torch.rand(B, 1, 1, 1, generator=generator) - 1)
    c = 1 + strength * (2 * torch.rand(B, 1, 1, 1, generator=generator) - 1)
    mean = rgb.mean(dim=(1, 2, 3), keepdim=True)
    return ((rgb - mean) * c.to(rgb) + mean * b.to(rgb)).clamp(0, 1)


def blur(rgb: torch.Tensor, chosen: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
    """Gaussian blur (5 x 5 taps, ``sigma`` pixels) of the views where ``chosen`` (B,) is True."""
    if not bool(chosen.any()):
        return rgb
    taps = torch.arange(-2, 3, dtype=rgb.dtype)
    g = torch.exp(-(taps**2) / (2 * sigma**2))
    g = g / g.sum()
    kernel = (g[:, None] * g[None, :]).expand(3, 1, 5, 5)
    blurred = functional.conv2d(functional.pad(rgb, (2, 2, 2, 2), mode="replicate"), kernel, groups=3)
    return torch.where(chosen.view(-1, 1, 1, 1), blurred, rgb)
