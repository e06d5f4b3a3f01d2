"""Pinhole helpers of ``recon.geometry``: the intrinsics of a subsampled image."""

from __future__ import annotations

import numpy as np
import pytest

from recon.geometry import nearest_indices, project, sampled_intrinsics
from recon.types import Intrinsics

CAMERA = Intrinsics(fx=585.0, fy=580.0, cx=320.0, cy=240.0, width=640, height=480)


@pytest.mark.parametrize("size", [(320, 240), (160, 120), (200, 150)])
def test_a_point_seen_at_a_taken_pixel_projects_onto_its_new_pixel(size: tuple[int, int]) -> None:
    """Depth subsampled at ``nearest_indices``: the point seen at source pixel (rows[v], cols[u]) must project to
    pixel (v, u) of the small image (exactly for an even spacing; else within the half source pixel by which the
    nearest pixel can miss)."""
    width, height = size
    rows, cols = nearest_indices(480, height), nearest_indices(640, width)
    small = sampled_intrinsics(CAMERA, rows, cols)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    src_u, src_v = cols[u].ravel(), rows[v].ravel()
    z = np.full(src_u.shape, 2.5)
    points = np.stack([(src_u - CAMERA.cx) / CAMERA.fx * z, (src_v - CAMERA.cy) / CAMERA.fy * z, z], axis=1)
    uv, _ = project(points, small)
    error = np.abs(uv - np.stack([u.ravel(), v.ravel()], axis=1))
    assert small.width == width and small.height == height
    assert error.max() < (1e-9 if 640 % width == 0 else 0.5 * width / 640), error.max()
    # Intrinsics.scaled, the pixel-centre convention, is a quarter of a pixel off at half size.
    if width == 320:
        off, _ = project(points, CAMERA.scaled(width, height))
        assert np.abs(off - uv).max() == pytest.approx(0.25)
