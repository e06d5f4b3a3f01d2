"""Keyframe spacing that follows the measured motion (``register.keyframes.policy=adaptive``, the default)."""

from __future__ import annotations

import numpy as np

from recon.config import KeyframeConfig, RegisterConfig
from recon.geometry import invert_pose, make_pose, so3_exp
from recon.pairwise.base import PairwiseMethodBase
from recon.stages.register import register_sequence
from recon.stages.register.keyframes import KeyframeSelector
from recon.synthetic import SyntheticConfig, render_sequence
from recon.types import Frame, PairResult


def _selector(every: int = 5) -> KeyframeSelector:
    config = RegisterConfig(keyframes=KeyframeConfig(every=every, translation=0.10, rotation_deg=10.0))
    return KeyframeSelector(lambda i: None, 100, config)


def test_the_interval_is_the_most_frames_whose_motion_stays_within_the_limits() -> None:
    selector = _selector()
    assert selector.interval == 1  # nothing is known of the motion at the start
    selector.observe(1, make_pose(np.eye(3), [0.007, 0, 0]))  # 7 mm a frame: 5 frames are 3.5 cm
    assert selector.interval == 5
    selector.observe(5, make_pose(np.eye(3), [0.13, 0, 0]))  # 13 cm: over the 10 cm limit, within 1.5x of it
    assert selector.interval == 5
    selector.observe(5, make_pose(np.eye(3), [0.25, 0, 0]))  # 5 cm a frame: 2 frames fit
    assert selector.interval == 2
    selector.observe(2, make_pose(so3_exp([0, np.radians(12.0), 0]), [0.01, 0, 0]))  # 12 deg: within 1.5x of 10
    assert selector.interval == 2
    selector.observe(2, make_pose(np.eye(3), [0.4, 0, 0]))  # far beyond the limit: frame to frame
    assert selector.interval == 1
    selector.observe(1, make_pose(np.eye(3), [0.007, 0, 0]))  # slow again: back to every 5th frame at once
    assert selector.interval == 5


def test_a_failed_pair_halves_the_interval() -> None:
    selector = _selector(every=8)
    selector.observe(1, np.eye(4))
    assert selector.interval == 8
    selector.observe(8, None)
    assert selector.interval == 4
    for _ in range(3):
        selector.observe(4, None)
    assert selector.interval == 1


class _Truth(PairwiseMethodBase):
    name = "truth"

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        assert frame_a.T_world_cam is not None and frame_b.T_world_cam is not None
        T = invert_pose(frame_a.T_world_cam) @ frame_b.T_world_cam
        return PairResult(T, True, confidence=0.9, information=np.eye(6))


def test_slow_video_keeps_every_fifth_frame_and_far_apart_frames_are_registered_frame_to_frame() -> None:
    config = RegisterConfig()
    config.refine.enabled = False
    slow = render_sequence(SyntheticConfig(n_frames=31, width=160, height=120)).to_sequence()  # 2 cm, 1 deg a frame
    result = register_sequence(slow.__getitem__, slow.timestamps, _Truth(), config)
    gaps = np.diff(result.keyframes)
    assert set(gaps[:-1].tolist()) == {5}  # odometry of frames 0 and 1 measured the motion before any keyframe pair
    fast = render_sequence(SyntheticConfig(n_frames=12, width=160, height=120, pan_deg_per_frame=8.0)).to_sequence()
    result = register_sequence(fast.__getitem__, fast.timestamps, _Truth(), config)
    assert result.keyframes.tolist() == list(range(12)) and result.counts["bridge"] == 0
