"""Keyframe selection (``register.keyframes``): every n-th usable frame, a spacing that follows the measured motion,
or a new one when the tracked motion grows.

The selector also records each examined frame's status (usable depth or not) and, for the ``motion`` policy, the
pose of every frame it tracked against its keyframe.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np

from recon.check import GeometricCheck
from recon.config import RegisterConfig
from recon.framecache import FrameGetter, valid_depth_pixels
from recon.geometry import rotation_angle_deg
from recon.odometry import refine_pose
from recon.types import Frame

logger = logging.getLogger(__name__)

_HYSTERESIS = 1.5
"""``adaptive``: the interval shrinks only when the motion over it exceeds the limits by this factor."""


class KeyframeSelector:
    """Yields keyframes (frame index, Frame) in order and records every examined frame's status.

    ``every_n``: the first usable frame of each window of ``keyframes.every`` frames, plus the last usable
    frame. ``adaptive``: the next keyframe ``interval`` frames after the last (the next usable frame from there),
    the interval set by ``observe`` from the motion of each registered keyframe pair, plus the last usable frame.
    ``motion``: tracks each frame against the current keyframe with ``refine_pose`` and starts a new
    keyframe when tracking fails, the motion or gap grows too large, or the depth overlap drops.
    """

    def __init__(self, frames: FrameGetter, n: int, config: RegisterConfig) -> None:
        self.frames, self.n, self.config = frames, n, config
        self.check = GeometricCheck(config.check)
        self.status = np.full(n, -1, dtype=np.int8)
        self.tracked: dict[int, tuple[int, np.ndarray]] = {}
        self.interval = 1
        """``adaptive``: frames from this keyframe to the next (first set by ``_probe_motion``)."""
        self._refused: set[tuple[int, int]] = set()
        self._retreat_to: int | None = None

    def observe(self, gap: int, T_prev_key: np.ndarray | None) -> None:
        """``adaptive``: the keyframe pair just registered, ``gap`` frames apart, moved by ``T_prev_key`` (None: it
        failed). The next interval is the most frames that the pair's motion per frame keeps within
        ``keyframes.translation`` and ``keyframes.rotation_deg``, between 1 and ``keyframes.every`` (it grows to that at
        once but shrinks only when the motion over the current interval exceeds the limits by ``_HYSTERESIS``); a
        failed pair halves it, so a recording whose frames are far apart is registered frame to frame."""
        if T_prev_key is None:
            self.interval = max(1, self.interval // 2)
            return
        fits = self._frames_within_limits(gap, T_prev_key)
        target = int(np.clip(np.floor(fits), 1, self.config.keyframes.every))
        # A spacing within half again of the limits is kept: handheld speed varies from pair to pair, and a spacing
        # that follows each pair's speed cost RedKitchen every 2nd frame 3.06 -> 3.50 cm.
        if target >= self.interval or fits * _HYSTERESIS < self.interval:
            self.interval = target

    def accepts(self, f: int, gap: int, T_prev_key: np.ndarray | None, refined: bool) -> bool:
        """``adaptive``: whether keyframe ``f``, registered ``gap`` frames after the last one with motion
        ``T_prev_key`` (None: failed; ``refined``: the dense refinement converged), is kept. A pair more than one
        frame apart that failed, whose refinement did not converge, or whose motion exceeds the limits by
        ``_HYSTERESIS`` is refused (once per pair): the selector then yields a frame closer to the last keyframe,
        at the spacing the motion allows (half the gap where no refined motion was measured), instead of leaving a
        weak pair in the graph (SUN3D fragment-1 every 5th frame: keyframes 10 and 15 original frames apart, ATE
        3.88 cm; with the refusal 2.68). Other policies keep every keyframe."""
        if self.config.keyframes.policy != "adaptive" or gap <= 1 or (f - gap, f) in self._refused:
            return True
        if T_prev_key is not None and refined:
            fits = self._frames_within_limits(gap, T_prev_key)
            if fits * _HYSTERESIS >= gap:
                return True
            self.interval = int(np.clip(np.floor(fits), 1, gap - 1))
        else:
            self.interval = max(1, gap // 2)
        self._refused.add((f - gap, f))
        self._retreat_to = f - gap + self.interval
        logger.debug("keyframe %d refused (%d frames after the last one); %d frames instead", f, gap, self.interval)
        return False

    def _frames_within_limits(self, gap: int, T_prev_key: np.ndarray) -> float:
        """How many frames of the motion per frame of ``T_prev_key`` (over ``gap`` frames) fit the limits."""
        kf = self.config.keyframes
        per_frame_t = float(np.linalg.norm(T_prev_key[:3, 3])) / max(gap, 1)
        per_frame_r = rotation_angle_deg(T_prev_key[:3, :3]) / max(gap, 1)
        return min(kf.translation / max(per_frame_t, 1e-9), kf.rotation_deg / max(per_frame_r, 1e-9))

    def usable(self, index: int) -> tuple[bool, Frame | None]:
        frame = self.frames(index)
        ok = valid_depth_pixels(frame) >= self.config.keyframes.min_depth_pixels
        self.status[index] = 1 if ok else 0
        return ok, frame

    def __iter__(self) -> Iterator[tuple[int, Frame]]:
        policy = self.config.keyframes.policy
        if policy == "motion":
            yield from self._by_motion()
        elif policy == "adaptive":
            yield from self._adaptive()
        else:
            yield from self._every_n()

    def _every_n(self) -> Iterator[tuple[int, Frame]]:
        step, last = self.config.keyframes.every, -1
        for start in range(0, self.n, step):
            for f in range(start, min(start + step, self.n)):
                ok, frame = self.usable(f)
                if ok:
                    assert frame is not None
                    last = f
                    yield f, frame
                    break
        yield from self._last_usable(last)

    def _adaptive(self) -> Iterator[tuple[int, Frame]]:
        f, last = 0, -1
        while True:
            if f >= self.n:  # end on the last usable frame, so that no frame lies past the last keyframe
                end = self._last_usable_frame(last)
                if end is None:
                    return
                f, frame = end
            else:
                ok, frame = self.usable(f)
                if not ok:
                    f += 1
                    continue
            assert frame is not None
            if last < 0:
                self._probe_motion(f, frame)
            self._retreat_to = None
            yield f, frame  # the caller registers it, asks accepts() and calls observe() before the next one
            if self._retreat_to is not None:
                f = self._retreat_to
                continue
            last = f
            f += self.interval

    def _probe_motion(self, f: int, frame: Frame) -> None:
        """The first interval, from RGB-D odometry of frame f to the next frame (a probe, not a keyframe pair): a
        first keyframe pair one frame apart would be a needless, weak edge on video. Far-apart frames, whose
        odometry is not accepted or fails the geometric check, start frame to frame."""
        following = self.frames(f + 1) if f + 1 < self.n else None
        if valid_depth_pixels(following) < self.config.keyframes.min_depth_pixels:
            return
        assert following is not None
        ref = refine_pose(frame, following, np.eye(4), self.config.refine)
        if ref.accepted and not self.check(frame, following, ref.T_a_b)[1]:
            self.observe(1, ref.T_a_b)

    def _last_usable(self, last: int) -> Iterator[tuple[int, Frame]]:
        """The last usable frame after keyframe ``last``, if any, so that no frame lies past the last keyframe."""
        end = self._last_usable_frame(last)
        if end is not None:
            yield end

    def _last_usable_frame(self, last: int) -> tuple[int, Frame] | None:
        """(index, frame) of the last usable frame after frame ``last`` (None: there is none); frames already known
        unusable are not read again."""
        for f in range(self.n - 1, last, -1):
            if self.status[f] != 0:
                ok, frame = self.usable(f)
                if ok:
                    assert frame is not None
                    return f, frame
        return None

    def _by_motion(self) -> Iterator[tuple[int, Frame]]:
        cfg = self.config
        key: tuple[int, Frame] | None = None
        last: tuple[int, Frame] | None = None
        T_prev = np.eye(4)
        for f in range(self.n):
            ok, frame = self.usable(f)
            if not ok:
                continue
            assert frame is not None
            last = (f, frame)
            if key is None or f - key[0] >= cfg.keyframes.max_gap or not self._keep(key[1], frame, T_prev, f):
                key, T_prev = (f, frame), np.eye(4)
                yield f, frame
            else:
                T_prev = self.tracked[f][1]
        if key is not None and last is not None and last[0] != key[0]:
            # End on the last usable frame, so that no frame lies past the last keyframe.
            del self.tracked[last[0]]
            yield last

    def _keep(self, key_frame: Frame, frame: Frame, T_prev: np.ndarray, f: int) -> bool:
        """Track ``frame`` against the keyframe; True (and recorded) while it stays within the thresholds."""
        cfg = self.config
        ref = refine_pose(key_frame, frame, T_prev, cfg.refine)
        if not ref.accepted:
            return False
        T = ref.T_a_b
        if (
            np.linalg.norm(T[:3, 3]) > cfg.keyframes.translation
            or rotation_angle_deg(T[:3, :3]) > cfg.keyframes.rotation_deg
        ):
            return False
        ov = self.check.overlap(key_frame, frame, T)
        if ov.overlap < cfg.keyframes.min_overlap:
            return False
        self.tracked[f] = (key_frame.index, T)
        return True
