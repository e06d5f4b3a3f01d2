"""The geometric check's overlap: by pixels and by the surface they see."""

from __future__ import annotations

import numpy as np

from recon.check import depth_overlap
from recon.types import Frame, Intrinsics

K = Intrinsics(80.0, 80.0, 31.5, 23.5, 64, 48)


def _frame(depth: np.ndarray) -> Frame:
    return Frame(0, 0.0, np.zeros((*depth.shape, 3), np.uint8), depth.astype(np.float32), K)


def test_the_area_share_weighs_each_pixel_by_the_surface_it_sees() -> None:
    """b sees a person 1 m away on its left half and a wall 3 m away on its right; in a, the person has moved
    away from the left half (a's depth there is 2 m). Half of b's pixels agree, but nine tenths of the surface they
    see: each pixel's footprint grows with the square of its depth."""
    near_far = np.full((48, 64), 3.0)
    near_far[:, :32] = 1.0
    moved = near_far.copy()
    moved[:, :32] = 2.0
    same = depth_overlap(_frame(near_far), _frame(near_far), np.eye(4), stride=1)
    assert same.overlap == same.area_overlap == 1.0
    ov = depth_overlap(_frame(moved), _frame(near_far), np.eye(4), stride=1)
    assert ov.overlap == 0.5
    assert abs(ov.area_overlap - 9.0 / 10.0) < 1e-9
