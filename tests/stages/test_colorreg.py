"""Colour-to-depth registration (recon.stages.colorreg): the model's coordinates, recovery of a planted
misregistration, the real unregistered 7-Scenes Kinect and the registered SUN3D."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import recon
from recon.stages.colorreg import ColorRegistration, estimate_color_registration, register_color
from recon.synthetic import SyntheticConfig, render_sequence
from recon.types import Intrinsics


@pytest.fixture(scope="module")
def rendered():
    return render_sequence(SyntheticConfig(n_frames=6, width=320, height=240))


def _unregister(color: np.ndarray, intrinsics: Intrinsics, reg: ColorRegistration) -> np.ndarray:
    """The colour a camera with focal ``reg.scale`` x and principal point offset ``shift`` would have seen
    (no baseline): image q shows the registered pixel p with q = c + s (p - c) + shift."""
    c = np.array([intrinsics.cx, intrinsics.cy])
    A = np.diag([1 / reg.scale] * 2)
    offset = c - (c + np.array([reg.shift_x, reg.shift_y])) / reg.scale
    M = np.hstack([A, offset[:, None]]).astype(np.float32)
    return cv2.warpAffine(
        color,
        M,
        (color.shape[1], color.shape[0]),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )


def test_color_coordinates_follow_the_model():
    intr = Intrinsics(fx=500.0, fy=500.0, cx=160.0, cy=120.0, width=320, height=240)
    depth = np.full((240, 320), 2.0, np.float32)
    depth[:, :100] = 1.0
    depth[0, 0] = 0.0  # a hole takes the parallax of the depth around it
    reg = ColorRegistration(scale=0.9, shift_x=3.0, shift_y=-2.0, baseline_x=0.025)
    map_x, map_y = reg.color_coordinates(depth, intr)
    for u, v, z in ((200, 50, 2.0), (50, 200, 1.0), (0, 0, 1.0)):
        assert map_x[v, u] == pytest.approx(160 + 0.9 * (u - 160) + 3 + 0.9 * 500 * 0.025 / z, abs=1e-3)
        assert map_y[v, u] == pytest.approx(120 + 0.9 * (v - 120) - 2, abs=1e-3)


def test_identity_leaves_the_image_alone(rendered):
    color = rendered.colors[0]
    assert register_color(color, rendered.depths[0], rendered.intrinsics, ColorRegistration()) is color


def test_recovers_a_planted_misregistration(rendered):
    intr = rendered.intrinsics
    planted = ColorRegistration(scale=0.9, shift_x=6.0, shift_y=-4.0)
    frames = [(_unregister(c, intr, planted), d) for c, d in zip(rendered.colors, rendered.depths, strict=True)]
    estimate = estimate_color_registration(frames, intr, frame_ids=range(len(frames)))
    got = estimate.registration
    assert estimate.applied and estimate.score > estimate.identity_score
    assert got.scale == pytest.approx(0.9, abs=0.015)
    # shift and baseline trade off at the scene's depth: compare where the centre pixel reads its colour
    mx, my = got.color_coordinates(rendered.depths[0], intr)
    px, py = planted.color_coordinates(rendered.depths[0], intr)
    centre = slice(100, 140), slice(140, 180)
    assert np.median(np.abs(mx[centre] - px[centre])) < 1.0
    assert np.median(np.abs(my[centre] - py[centre])) < 1.0
    # resampling undoes the planted offset: the image is back within a grey level or so of the original
    colour, depth = frames[0]
    restored = register_color(colour, depth, intr, got).astype(float)
    inner = slice(30, 210), slice(40, 280)
    before = np.abs(colour.astype(float) - rendered.colors[0])[inner].mean()
    after = np.abs(restored - rendered.colors[0])[inner].mean()
    assert after < 0.3 * before


def test_registered_frames_are_not_changed(rendered):
    frames = list(zip(rendered.colors, rendered.depths, strict=True))
    estimate = estimate_color_registration(frames, rendered.intrinsics)
    assert not estimate.applied


def _sample(sequence, count=8):
    ids = np.linspace(0, len(sequence) - 1, count).astype(int)
    return [sequence.load(int(i)) for i in ids]


def test_real_kinect_v1_colour_is_registered(shared_data):
    """7-Scenes stores Kinect v1 colour unregistered: the colour camera's focal length is about 525 px
    against the depth camera's 585 (ratio 0.897), and it sits about 2.5 cm to the side."""
    sequence = recon.open_sequence(shared_data / "7scenes-redkitchen")
    estimate = estimate_color_registration(_sample(sequence), sequence.intrinsics)
    assert estimate.applied
    assert estimate.registration.scale == pytest.approx(525 / 585, abs=0.015)
    assert estimate.score > 1.5 * estimate.identity_score


def test_registered_real_colour_is_kept(shared_data):
    sequence = recon.open_sequence(shared_data / "sun3d-studyroom" / "fragment-2-rgbd-frames")
    assert not estimate_color_registration(_sample(sequence), sequence.intrinsics).applied


def test_noise_and_tiny_images_are_never_registered():
    rng = np.random.default_rng(0)
    for h, w in ((12, 16), (120, 160), (480, 640)):
        intr = Intrinsics(fx=float(w), fy=float(w), cx=w / 2, cy=h / 2, width=w, height=h)
        frames = [(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), rng.uniform(0.5, 3, (h, w)).astype(np.float32))]
        estimate = estimate_color_registration(frames + [(frames[0][0], np.zeros((h, w), np.float32))], intr)
        assert not estimate.applied and estimate.score >= estimate.identity_score
