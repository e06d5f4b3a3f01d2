"""Decoding colour and depth images with the checks every reader needs.

Every failure is an ``InputError`` naming the file: missing, corrupt or truncated, wrong bit depth,
wrong size.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from recon.errors import InputError


def read_color(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB. ``size`` = (width, height) the image must have, if given."""
    image = _imread(path, cv2.IMREAD_COLOR)
    if image.dtype != np.uint8:
        image = (image / 257).astype(np.uint8) if image.dtype == np.uint16 else image.astype(np.uint8)
    rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    _check_size(path, rgb, size)
    return rgb


def read_depth(
    path: Path, scale: float, size: tuple[int, int] | None = None, invalid: tuple[int, ...] = ()
) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid, from a 16-bit PNG holding ``scale`` units per metre.

    ``invalid`` lists raw values that mean "no measurement" besides 0 (7-Scenes writes 65535).
    """
    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise InputError(path, f"depth image has {raw.shape[2]} channels, expected 1")
    if raw.dtype == np.uint8:
        raise InputError(path, "depth image is 8-bit; expected 16-bit depth (uint16)")
    if raw.dtype not in (np.uint16, np.float32):
        raise InputError(path, f"depth image has unsupported type {raw.dtype}")
    depth = raw.astype(np.float32) / np.float32(scale) if raw.dtype == np.uint16 else raw.copy()
    bad = ~np.isfinite(depth) | (depth < 0)
    for value in invalid:
        bad |= raw == value
    depth[bad] = 0.0
    _check_size(path, depth, size)
    return depth


def _imread(path: Path, flags: int) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file does not exist")
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise InputError(path, "cannot decode image (corrupt, truncated or not an image)")
    return image


def _check_size(path: Path, image: np.ndarray, size: tuple[int, int] | None) -> None:
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        raise InputError(
            path, f"image is {image.shape[1]}x{image.shape[0]}, expected {size[0]}x{size[1]} like the other frames"
        )
