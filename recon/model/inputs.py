"""Frames to model inputs: resize colour and depth to the model's resolution, scale intrinsics."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from recon.geometry import nearest_indices
from recon.types import Intrinsics


def resize_frame(
    color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, height: int, width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resize one RGB-D frame for the model.

    color: (H0, W0, 3) uint8; depth: (H0, W0) float32 metres, 0 invalid. Returns color (height, width, 3)
    uint8 (area average), depth (height, width) float32 (nearest pixel: averaging would blend
    foreground, background and invalid zeros into depths that exist nowhere) and K (3, 3) float32 at
    the new size.
    """
    h0, w0 = depth.shape
    K = intrinsics.scaled(width, height).K.astype(np.float32) if (w0, h0) != (width, height) else intrinsics.K
    if color.shape[:2] != (h0, w0):
        raise ValueError(f"colour {color.shape[:2]} and depth {depth.shape} sizes differ")
    if (h0, w0) == (height, width):
        return color, depth.astype(np.float32), np.asarray(K, dtype=np.float32)
    # OpenCV's area average: 20x faster than torch's on a 640 x 480 frame, and the same pixels at integer factors.
    color_small = cv2.resize(np.ascontiguousarray(color), (width, height), interpolation=cv2.INTER_AREA)
    depth_small = depth[nearest_indices(h0, height)][:, nearest_indices(w0, width)].astype(np.float32)
    return color_small, depth_small, np.asarray(K, dtype=np.float32)


def to_batch(
    colors: list[np.ndarray], depths: list[np.ndarray], Ks: list[np.ndarray], device: torch.device | str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stack resized frames: rgb (B, 3, H, W) float32 in [0, 1], depth (B, H, W) metres, K (B, 3, 3)."""
    rgb = torch.from_numpy(np.stack(colors)).permute(0, 3, 1, 2).float().div_(255.0)
    depth = torch.from_numpy(np.stack(depths).astype(np.float32))
    K = torch.from_numpy(np.stack(Ks).astype(np.float32))
    return rgb.to(device), depth.to(device), K.to(device)
