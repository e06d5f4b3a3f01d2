"""``RefinedRegistration``'s second refinement: ICP's pose where it holds more of the scene's surface.

Real frames: SUN3D fragment 2 with a walker drawn in (``recon.synthetic.walkers_sequence``, as the robustness
benchmark's walker copy), frames 12 and 14: the walker, about 1.5 m from the camera, covers a fifth of the pixels and
moves about 6 cm between them, while the camera moves 3 cm (the recording's ground truth). The base method is the
identity, so each pose is the refinement's own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import recon
from recon.config import RefineConfig, RegisterConfig
from recon.geometry import invert_pose
from recon.pairwise import make_method
from recon.pairwise.refined import EdgeEstimate, RefinedRegistration
from recon.synthetic import SyntheticConfig, render_sequence, walkers_sequence
from recon.types import Frame


@pytest.fixture(scope="module")
def frames(shared_data: Path) -> tuple[tuple[Frame, Frame], tuple[Frame, Frame]]:
    """((frame 12, frame 14) with the walker, the same frames as recorded)."""
    plain = recon.open_sequence(shared_data / "sun3d-studyroom" / "fragment-2-rgbd-frames")
    walked = walkers_sequence(plain, count=1, seed=0)
    return (walked[12], walked[14]), (plain[12], plain[14])


def _estimate(
    frame_a: Frame, frame_b: Frame, surface_margin: float = RefineConfig.surface_margin, by_surface: bool = True
) -> EdgeEstimate:
    config = RegisterConfig(refine=RefineConfig(surface_margin=surface_margin))
    method = RefinedRegistration(make_method("identity"), config, by_surface=by_surface)
    return method.estimate_many([(frame_a, frame_b)])[0]


def _error_m(frame_a: Frame, frame_b: Frame, estimate: EdgeEstimate) -> float:
    truth = invert_pose(frame_a.T_world_cam) @ frame_b.T_world_cam
    return float(np.linalg.norm((invert_pose(truth) @ estimate.result.T_a_b)[:3, 3]))


def test_the_surface_holds_the_room_where_a_walker_holds_the_odometry(
    frames: tuple[tuple[Frame, Frame], tuple[Frame, Frame]],
) -> None:
    (a, b), _ = frames
    for odometry in (_estimate(a, b, surface_margin=0.0), _estimate(a, b, by_surface=False)):  # off; loops' use
        assert odometry.refined and not odometry.by_surface
        assert _error_m(a, b, odometry) > 0.05  # the walker's motion, not the camera's
    chosen = _estimate(a, b)
    assert chosen.success and chosen.refined and chosen.by_surface
    assert _error_m(a, b, chosen) < 0.02


def test_without_a_mover_the_odometrys_pose_is_kept(frames: tuple[tuple[Frame, Frame], tuple[Frame, Frame]]) -> None:
    _, (a, b) = frames
    chosen = _estimate(a, b)
    assert chosen.refined and not chosen.by_surface and _error_m(a, b, chosen) < 0.02


def test_an_icp_stuck_near_a_far_start_does_not_win() -> None:
    """The synthetic room with Kinect-like depth noise, frames 9 cm apart, from the identity: ICP stays 5-9 cm off
    (its basin is its 3 cm correspondence distance) yet finds a few percent more of b's surface agreeing than the true
    pose does (noisy far depth near the 3 m cut); it loses a tenth of the depth pixels' agreement, so the odometry's
    pose (within a centimetre) stays."""
    room = render_sequence(SyntheticConfig(n_frames=6, width=320, height=240, depth_noise_std=0.004))
    seq = room.to_sequence()
    chosen = _estimate(seq[0], seq[5])
    truth = invert_pose(room.poses[0]) @ room.poses[5]
    assert chosen.refined and not chosen.by_surface
    assert np.linalg.norm((invert_pose(truth) @ chosen.result.T_a_b)[:3, 3]) < 0.01
