"""Keyframe spacing that follows the measured motion (``register.keyframes.policy=adaptive``, the default); the
whole register stage with it: ``tests/stages/test_register.py``."""

from __future__ import annotations

import numpy as np

from recon.config import KeyframeConfig, RegisterConfig
from recon.geometry import make_pose, so3_exp
from recon.stages.register.keyframes import KeyframeSelector
from recon.types import Frame, Intrinsics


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


def _flat_frame(index: int, depth: float) -> Frame:
    intrinsics = Intrinsics(fx=40.0, fy=40.0, cx=16.0, cy=12.0, width=32, height=24)
    return Frame(index, index / 30.0, np.zeros((24, 32, 3), np.uint8), np.full((24, 32), depth, np.float32), intrinsics)


def test_a_keyframe_too_far_from_the_last_is_refused_and_a_closer_frame_yielded() -> None:
    config = RegisterConfig(keyframes=KeyframeConfig(every=5, translation=0.10, rotation_deg=10.0, min_depth_pixels=10))
    # Frame 1 has no depth, so the first-interval probe learns nothing and frame 1 is never a keyframe.
    selector = KeyframeSelector(lambda i: _flat_frame(i, 0.0 if i == 1 else 2.0), 30, config)
    frames = iter(selector)
    assert next(frames)[0] == 0
    selector.observe(1, make_pose(np.eye(3), [0.007, 0, 0]))  # slow: every 5th frame
    assert next(frames)[0] == 5
    fast = make_pose(np.eye(3), [0.40, 0, 0])  # 8 cm a frame: one frame fits the 10 cm limit
    assert not selector.accepts(5, 5, fast, refined=True)
    assert next(frames)[0] == 2  # 0 + 1 frame, and frame 1 is unusable
    assert selector.accepts(2, 2, make_pose(np.eye(3), [0.12, 0, 0]), refined=True)  # within 1.5x of the limit
    selector.observe(2, make_pose(np.eye(3), [0.12, 0, 0]))
    assert selector.interval == 1
    assert next(frames)[0] == 3
    assert selector.accepts(3, 1, None, refined=False)  # a pair one frame apart is always kept
    selector.observe(1, make_pose(np.eye(3), [0.007, 0, 0]))
    assert next(frames)[0] == 8
    assert not selector.accepts(8, 5, make_pose(np.eye(3), [0.01, 0, 0]), refined=False)  # did not converge
    assert next(frames)[0] == 5  # half the gap
    # Refused once per pair: the same pair again (where every frame in between is unusable) is kept, so the
    # selector always moves on.
    assert selector.accepts(8, 5, None, refined=False)
    assert not selector.accepts(9, 6, None, refined=False)  # another pair is judged afresh


def test_the_last_usable_frame_ends_the_keyframes() -> None:
    config = RegisterConfig(keyframes=KeyframeConfig(every=5, min_depth_pixels=10))
    selector = KeyframeSelector(lambda i: _flat_frame(i, 0.0 if i in (1, 11) else 2.0), 12, config)
    frames = iter(selector)
    assert next(frames)[0] == 0
    selector.observe(1, make_pose(np.eye(3), [0.007, 0, 0]))
    assert [next(frames)[0], next(frames)[0]] == [5, 10]
    assert list(frames) == []  # frame 11 has no depth: 10 is the last keyframe
