"""Lens undistortion: a distorted camera's frames resampled onto the pinhole camera the later stages assume."""

from __future__ import annotations

import cv2
import numpy as np

from recon.config import load_config
from recon.stages.prepare import prepare_sequence
from recon.stages.undistort import undistortion
from recon.types import Intrinsics, Sequence

DISTORTED = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))  # TUM fr1


def _dots(points: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    image = np.zeros(shape, np.uint8)
    for x, y in points:
        cv2.circle(image, (round(x), round(y)), 3, 255, -1)
    return image


def _centroids(image: np.ndarray) -> np.ndarray:
    count, _, _, centres = cv2.connectedComponentsWithStats((image > 127).astype(np.uint8))
    return centres[1:count]


def test_points_land_where_the_pinhole_camera_projects_them() -> None:
    grid = np.stack(np.meshgrid(np.linspace(-0.6, 0.6, 7), np.linspace(-0.45, 0.45, 5)), -1).reshape(-1, 2)
    points = np.c_[grid, np.full(len(grid), 2.0)]  # a wall of dots 2 m ahead, out to the image's corners
    seen, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), DISTORTED.K, np.array(DISTORTED.distortion))
    recorded = _dots(seen.reshape(-1, 2), (480, 640))
    resampling = undistortion(DISTORTED)
    assert resampling is not None and resampling.intrinsics.distortion is None
    color, depth = resampling.apply(np.dstack([recorded] * 3), np.full((480, 640), 2.0, np.float32))
    expected, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), resampling.intrinsics.K, None)
    found = _centroids(color[..., 0])
    assert len(found) == len(points)
    nearest = np.linalg.norm(found[:, None] - expected.reshape(1, -1, 2), axis=2).min(axis=1)
    assert nearest.max() < 1.0  # pixels (dots drawn at whole pixels)
    straight = np.linalg.norm(seen.reshape(-1, 2)[:, None] - expected.reshape(1, -1, 2), axis=2).min(axis=1)
    assert straight.max() > 5  # as recorded, the corner dots lie 5+ pixels from the pinhole projection
    assert set(np.unique(depth)) <= {0.0, 2.0}  # nearest: depth is never blended across pixels


def test_no_distortion_means_no_resampling_and_prepare_applies_it_on_request() -> None:
    assert undistortion(Intrinsics(500, 500, 320, 240, 640, 480)) is None
    assert undistortion(Intrinsics(500, 500, 320, 240, 640, 480, (0.0, 0.0, 0.0, 0.0))) is None
    frame = (np.zeros((480, 640, 3), np.uint8), np.full((480, 640), 1.5, np.float32))
    sequence = Sequence("distorted", "test", DISTORTED, np.arange(3) / 30.0, load=lambda i: frame)
    off = prepare_sequence(sequence, load_config())
    assert off.sequence.intrinsics == DISTORTED and off.undistortion is None  # the default leaves frames as they are
    on = prepare_sequence(sequence, load_config(overrides=["input.undistort=true"]))
    assert on.sequence.intrinsics.distortion is None and on.undistortion["distortion"] == list(DISTORTED.distortion)
    color, depth = on.sequence.load(1)
    assert color.shape == (480, 640, 3) and depth.shape == (480, 640) and np.all(depth[100:380, 100:540] == 1.5)
