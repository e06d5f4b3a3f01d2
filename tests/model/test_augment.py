"""Training augmentations: a roll is an exact camera roll, photometric changes keep the image in range."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from recon.check import depth_overlap
from recon.geometry import invert_pose
from recon.model.augment import blur, jitter_photometric, roll_frame, roll_pose, roll_views
from recon.synthetic import SyntheticConfig, render_sequence
from recon.types import Frame


@pytest.fixture(scope="module")
def frame() -> Frame:
    return render_sequence(SyntheticConfig(n_frames=1, width=160, height=120)).to_sequence()[0]


@pytest.mark.parametrize("angle", [-60.0, 25.0, 90.0])
def test_a_rolled_view_is_the_same_camera_rolled_about_its_axis(frame: Frame, angle: float) -> None:
    rolled = roll_frame(frame, angle)
    # Under the roll's relative pose the rolled depth lands on the original depth (edges and corners aside) ...
    T_cam_rolled = roll_pose(angle)
    assert depth_overlap(frame, rolled, T_cam_rolled, 0.01, 0.0).overlap > 0.97
    # ... and not under the identity: the roll is really there, in the direction roll_pose says.
    assert depth_overlap(frame, rolled, np.eye(4), 0.01, 0.0).overlap < 0.7
    assert depth_overlap(frame, rolled, invert_pose(T_cam_rolled), 0.01, 0.0).overlap < 0.7
    assert rolled.T_world_cam is not None and frame.T_world_cam is not None
    np.testing.assert_allclose(rolled.T_world_cam, frame.T_world_cam @ T_cam_rolled)
    assert rolled.color.dtype == np.uint8 and rolled.color.shape == frame.color.shape


def test_a_roll_of_zero_changes_nothing_and_a_batch_rolls_each_view_by_its_angle(frame: Frame) -> None:
    rgb = torch.from_numpy(frame.color).permute(2, 0, 1)[None].float().repeat(2, 1, 1, 1) / 255
    depth = torch.from_numpy(frame.depth)[None].repeat(2, 1, 1)
    K = torch.from_numpy(frame.intrinsics.K.astype(np.float32))[None].repeat(2, 1, 1)
    out_rgb, out_depth = roll_views(rgb, depth, K, torch.tensor([0.0, 30.0]))
    torch.testing.assert_close(out_rgb[0], rgb[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(out_depth[0], depth[0])
    np.testing.assert_array_equal(out_depth[1].numpy(), roll_frame(frame, 30.0).depth)


def test_photometric_jitter_and_blur_stay_in_range_and_change_the_image() -> None:
    generator = torch.Generator().manual_seed(0)
    rgb = torch.rand(4, 3, 24, 32, generator=generator)
    jittered = jitter_photometric(rgb, 0.3, generator)
    assert jittered.shape == rgb.shape and float(jittered.min()) >= 0 and float(jittered.max()) <= 1
    assert not torch.allclose(jittered, rgb)
    chosen = torch.tensor([True, False, True, False])
    blurred = blur(rgb, chosen)
    assert torch.equal(blurred[1], rgb[1]) and torch.equal(blurred[3], rgb[3])
    assert float(blurred[0].std()) < float(rgb[0].std())  # smoothing lowers the variance of noise
