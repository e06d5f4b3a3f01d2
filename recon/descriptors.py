"""Global appearance descriptors of frames, for loop-closure candidates.

``appearance_descriptor`` is a cheap default that needs no model: a normalised colour thumbnail, a grid of
gradient-orientation histograms and a hue-saturation histogram, each block L2-normalised and weighted. The register
stage computes one per keyframe while the frame is decoded; the loops stage compares them.
"""

from __future__ import annotations

from collections.abc import Iterable

import cv2
import numpy as np

from recon.types import Frame

_THUMB_SIZE = (16, 12)  # (width, height) of the colour thumbnail
_GRAD_SIZE = (64, 48)  # (width, height) of the image the gradient histograms are computed on
_GRAD_CELLS = (4, 4)  # (columns, rows) of the gradient-histogram grid
_GRAD_BINS = 8  # unsigned orientation bins over [0, pi)
_HS_BINS = (8, 4)  # hue x saturation bins
_BLOCK_WEIGHTS = (1.0, 1.0, 0.5)  # thumbnail, gradients, colour histogram


def appearance_descriptor(frame: Frame | np.ndarray) -> np.ndarray:
    """A cheap global appearance descriptor of one frame, (D,) float32, L2-normalised (D = 736).

    frame: a ``Frame`` or its colour image (H, W, 3) uint8 RGB; depth is not used. Three blocks, each
    L2-normalised, weighted and concatenated: a 16 x 12 colour thumbnail with each channel standardised
    (insensitive to exposure), 8-bin unsigned gradient-orientation histograms on a 4 x 4 grid of a
    64 x 48 grey image, and a square-rooted 8 x 4 hue-saturation histogram (viewpoint-tolerant). Any
    image size works; descriptors of the same camera are comparable by their dot product (cosine).
    """
    color = frame.color if isinstance(frame, Frame) else np.asarray(frame)
    if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {color.shape} {color.dtype}")
    blocks = (_thumbnail_block(color), _gradient_block(color), _hue_saturation_block(color))
    parts = [w * _unit(b) for w, b in zip(_BLOCK_WEIGHTS, blocks, strict=True)]
    return _unit(np.concatenate(parts)).astype(np.float32)


def appearance_descriptors(frames: Iterable[Frame | np.ndarray]) -> np.ndarray:
    """(N, D) float32 ``appearance_descriptor`` of each frame (or RGB image), in order."""
    rows = [appearance_descriptor(f) for f in frames]
    if not rows:
        return np.zeros((0, 0), dtype=np.float32)
    return np.stack(rows)


def normalize_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """(N, D) float32 rows scaled to unit L2 norm (all-zero rows stay zero); accepts any (N, D) array."""
    d = np.asarray(descriptors, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"descriptors must be (N, D), got shape {d.shape}")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return d / np.where(norm > 0, norm, 1.0)


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _thumbnail_block(color: np.ndarray) -> np.ndarray:
    """(16 * 12 * 3,) thumbnail, blurred before the area resize, each channel zero-mean and unit-std."""
    small = cv2.resize(color, _THUMB_SIZE, interpolation=cv2.INTER_AREA).astype(np.float64)
    small = cv2.GaussianBlur(small, (3, 3), 0.8)
    small -= small.mean(axis=(0, 1))
    small /= small.std(axis=(0, 1)) + 1e-6
    return small.reshape(-1)


def _gradient_block(color: np.ndarray) -> np.ndarray:
    """(4 * 4 * 8,) HOG-like block: magnitude-weighted orientation histograms per cell, each cell normalised."""
    grey = cv2.cvtColor(cv2.resize(color, _GRAD_SIZE, interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
    grey = grey.astype(np.float32) / 255.0
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    magnitude = np.hypot(gx, gy)
    angle = np.mod(np.arctan2(gy, gx), np.pi)
    bins = np.minimum((angle / np.pi * _GRAD_BINS).astype(np.int64), _GRAD_BINS - 1)
    h, w = grey.shape
    cols, rows = _GRAD_CELLS
    cell = (np.arange(h)[:, None] * rows // h) * cols + (np.arange(w)[None, :] * cols // w)
    index = cell * _GRAD_BINS + bins
    hist = np.bincount(index.reshape(-1), weights=magnitude.reshape(-1), minlength=cols * rows * _GRAD_BINS)
    hist = hist.reshape(cols * rows, _GRAD_BINS)
    hist /= np.linalg.norm(hist, axis=1, keepdims=True) + 1e-6
    hist = np.sqrt(hist)  # soften dominant orientations
    return (hist - hist.mean()).reshape(-1)


def _hue_saturation_block(color: np.ndarray) -> np.ndarray:
    """(8 * 4,) square-rooted, L1-normalised hue-saturation histogram (Hellinger kernel under the dot product)."""
    small = cv2.resize(color, _GRAD_SIZE, interpolation=cv2.INTER_AREA)
    hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV)  # H in [0, 180), S in [0, 256)
    hue = np.minimum(hsv[..., 0].astype(np.int64) * _HS_BINS[0] // 180, _HS_BINS[0] - 1)
    sat = np.minimum(hsv[..., 1].astype(np.int64) * _HS_BINS[1] // 256, _HS_BINS[1] - 1)
    hist = np.bincount((hue * _HS_BINS[1] + sat).reshape(-1), minlength=_HS_BINS[0] * _HS_BINS[1]).astype(np.float64)
    return np.sqrt(hist / max(hist.sum(), 1.0))
