"""Helpers of ``recon.geometry``: the intrinsics of a subsampled image, rotations read from text."""

from __future__ import annotations

import numpy as np
import pytest

from recon.geometry import (
    invert_pose,
    make_pose,
    nearest_indices,
    orthonormalize_poses,
    project,
    rotation_angle_deg,
    sampled_intrinsics,
    so3_exp,
)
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


def test_a_rotation_stored_off_orthonormal_is_projected_onto_the_nearest_rotation() -> None:
    """As 7-Scenes stores its poses (determinant 0.9997): the pose composed with its own inverse must read 0
    degrees, where the stored matrix reads about a degree; an orthonormal pose is kept bit for bit."""
    rng = np.random.default_rng(0)
    exact = np.stack([make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(5)])
    stored = exact.copy()
    stored[:, :3, :3] *= 1 - 1.5e-4
    stored[:, 0, 1] += 1e-4
    assert np.all(rotation_angle_deg((invert_pose(stored) @ stored)[:, :3, :3]) > 0.5)
    fixed = orthonormalize_poses(stored)
    R = fixed[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(R, exact[:, :3, :3], atol=1e-3) and np.array_equal(fixed[:, :3, 3], stored[:, :3, 3])
    assert np.all(rotation_angle_deg((invert_pose(fixed) @ fixed)[:, :3, :3]) < 1e-5)
    assert np.array_equal(orthonormalize_poses(exact), exact)
