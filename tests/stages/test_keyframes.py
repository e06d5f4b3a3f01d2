"""Keyframe spacing that follows the measured motion (``register.keyframes.policy=adaptive``, the default); the
whole register stage with it: ``tests/stages/test_register.py``."""

from __future__ import annotations

import numpy as np

from recon.config import KeyframeConfig, RegisterConfig
from recon.geometry import make_pose, so3_exp
from recon.stages.register.keyframes import KeyframeSelector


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
