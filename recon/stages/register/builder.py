"""The pose graph of a sequence's keyframes, built one keyframe at a time.

Each new keyframe is registered to the previous one (and, with ``register.skip_edges``, the one before), optionally
tracked against the model (``tracking.ModelTracker``), and chained; a failed pair is bridged by constant velocity,
and a long run of failures starts a new segment.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from recon.config import RegisterConfig
from recon.descriptors import appearance_descriptor
from recon.framecache import FrameGetter, valid_depth_pixels
from recon.geometry import invert_pose, scale_motion
from recon.pairwise.refined import EdgeEstimate, RefinedRegistration
from recon.stages.register.tracking import ModelTracker
from recon.types import Edge, Frame

logger = logging.getLogger(__name__)

KeyframeJudge = Callable[[int, int, np.ndarray | None, bool], bool]
"""(keyframe index, frames after the last keyframe, the pair's T_a_b or None where it failed, refined) -> keep it."""


class GraphBuilder:
    """Adds keyframes one at a time: registers them to their predecessors, chains poses, bridges, segments."""

    def __init__(
        self, method: RefinedRegistration, config: RegisterConfig, frames: FrameGetter, track_model: bool
    ) -> None:
        self.method, self.config, self.frames = method, config, frames
        self.keyframes: list[int] = []
        self.segments: list[int] = []
        self.poses: list[np.ndarray] = []
        self.descriptors: list[np.ndarray] = []
        self.edges: list[Edge] = []
        self.failures: list[dict[str, Any]] = []
        self.counts: dict[str, int] = {
            "odometry": 0,
            "skip": 0,
            "bridge": 0,
            "odometry_failed": 0,
            "skip_failed": 0,
            "model_tracked": 0,
            "keyframes_refused": 0,
        }
        self.tracker = ModelTracker(config) if track_model else None
        self.tracked: dict[int, tuple[int, np.ndarray]] = {}  # frames between keyframes tracked against the model
        self.window: list[Frame] = []  # the last two keyframes
        self.last_motion: tuple[np.ndarray, int] | None = None  # (T_{k-1}_k, frame gap) of the last good pair
        self.last_linked = 0
        self.last_pair: tuple[int, np.ndarray | None] | None = None
        """(frame gap, T_{k-1}_k or None where it failed) of the last keyframe pair registered (None: none yet)."""
        self.model_holds = False
        """Whether the last keyframe edge took its pose from frame-to-model tracking."""

    def add(self, f: int, frame: Frame, accepts: KeyframeJudge | None = None) -> bool:
        """Register keyframe ``f`` to the last one(s) and chain it; False (nothing recorded) where ``accepts``
        (frame, gap, the pair's ``T_a_b`` or None, refined) refuses the consecutive pair."""
        if not self.keyframes:
            self._start_segment(f, frame, 0)
            return True
        prev = self.window[-1]
        segment = self.segments[-1]
        guess = self._constant_velocity(f - prev.index)
        first = self.window[0]
        with_skip = self.config.skip_edges and len(self.window) == 2 and self.segments[-2] == segment
        skip: EdgeEstimate | None = None
        if self.tracker is None and with_skip:  # both pairs in one batch of the base method
            consecutive, skip = self.method.estimate_many([(prev, frame), (first, frame)], [guess, None])
        else:
            consecutive = self._consecutive(prev, frame, guess)
        measured = consecutive.result.T_a_b if consecutive.success else None
        converged = consecutive.refined or not self.config.refine.enabled
        if accepts is not None and not accepts(f, f - prev.index, measured, converged):
            return False
        if self.tracker is not None:
            consecutive, modelled = self._track_model(prev, frame, consecutive)
            self.model_holds = modelled
            if with_skip and not modelled:
                # Beside a model-tracked edge a frame-to-frame skip edge is a weaker measurement of the same
                # motion that pulls against it (RedKitchen with model tracking: 3.29 cm with skip edges, 2.91
                # without), so it is registered only where the model's pose was not used.
                skip = self.method.estimate_many([(first, frame)], [None])[0]
        self.last_pair = (f - prev.index, consecutive.result.T_a_b if consecutive.success else None)
        self._record(prev.index, f, consecutive, "odometry")
        if skip is not None:
            self._record(first.index, f, skip, "skip")
        if consecutive.success:
            pose = self.poses[-1] @ consecutive.result.T_a_b
            self.last_motion = (consecutive.result.T_a_b, f - prev.index)
        elif skip is not None and skip.success:
            # The skip edge is judged by the robust solver; a weak trusted bridge with the motion it implies
            # keeps the graph connected over trusted edges whatever the solver decides.
            pose = self.poses[-2] @ skip.result.T_a_b
            self._bridge(prev.index, f, invert_pose(self.poses[-1]) @ pose, consecutive.result.reason)
        elif self.last_motion is None or f - self.last_linked > self.config.lost_after_frames:
            # Without any measured motion in this segment a constant-velocity bridge would only say "did not move".
            why = (
                "the segment's first keyframe pair failed (no motion to bridge with)"
                if self.last_motion is None
                else f"no keyframe pair registered for {f - self.last_linked} frames "
                f"(> register.lost_after_frames={self.config.lost_after_frames})"
            )
            reason = f"{why}: {consecutive.result.reason}; segment {segment + 1} starts"
            self.failures.append({"kind": "tracking_lost", "frames": [prev.index, f], "reason": reason})
            logger.warning("keyframes %d-%d: tracking lost, %s", prev.index, f, reason)
            self._start_segment(f, frame, segment + 1)
            return True
        else:
            pose = self.poses[-1] @ guess
            self._bridge(prev.index, f, guess, consecutive.result.reason)
        if consecutive.success or (skip is not None and skip.success):
            self.last_linked = f
        self._append(f, frame, segment, pose)
        return True

    def _consecutive(self, prev: Frame, frame: Frame, guess: np.ndarray) -> EdgeEstimate:
        """The pair (last keyframe, ``frame``). While frame-to-model tracking holds, the motion guess refined: the
        camera moves smoothly there, the pose only starts the tracking (whose pose replaces it) and a guess-refined
        pair costs a fifth of the base method's; the base method (with its cascade) otherwise and where that fails.
        """
        if self.model_holds:
            estimate = self.method.estimate_from_guess(prev, frame, guess)
            if estimate is not None:
                return estimate
        return self.method.estimate_many([(prev, frame)], [guess])[0]

    def _track_model(self, prev: Frame, frame: Frame, estimate: EdgeEstimate) -> tuple[EdgeEstimate, bool]:
        """Track the frames after keyframe ``prev`` up to keyframe ``frame`` against the model.

        Each frame starts from the last one's model pose moved by an even share of the edge's motion; those
        accepted are fused and, while the model is mature (``tracking.min_frames``), recorded (``self.tracked``)
        relative to ``prev``. Returns ``estimate`` with the relative pose of the two keyframes' model poses where
        ``frame``'s tracking is accepted and passes the geometric check and the model was mature, else
        ``estimate`` unchanged; and whether the model's pose was used. When the edge failed or ``frame`` was
        not tracked, the model restarts from ``frame``, so that only poses consistent with it are ever fused.
        """
        tracker = self.tracker
        assert tracker is not None
        if not estimate.success:
            tracker.restart(frame)
            return estimate, False
        T_model_prev = T_model = tracker.pose
        step = scale_motion(estimate.result.T_a_b, 1.0 / (frame.index - prev.index))
        for g in range(prev.index + 1, frame.index):
            T_model = T_model @ step
            if (g - prev.index) % self.config.tracking.every:
                continue
            between = self.frames(g)
            if between is not None and valid_depth_pixels(between) >= self.config.keyframes.min_depth_pixels:
                mature = tracker.mature
                tracked = tracker.track(between, T_model)
                if tracked is not None:
                    T_model = tracked
                    if mature:
                        self.tracked[g] = (prev.index, invert_pose(T_model_prev) @ T_model)
        mature = tracker.mature
        tracked = tracker.track(frame, T_model @ step)
        problem = "not tracked"
        if tracked is not None:
            T = invert_pose(T_model_prev) @ tracked
            overlap, problem = self.method.check(prev, frame, T)
        if problem:
            logger.debug("keyframe %d: frame-to-model pose not used (%s); the model restarts", frame.index, problem)
            tracker.restart(frame)
            return estimate, False
        tracker.pose = tracked
        if not mature:
            return estimate, False
        self.counts["model_tracked"] += 1
        result = replace(estimate.result, T_a_b=T)
        return replace(estimate, result=result, overlap=overlap.overlap, residual=overlap.residual), True

    def _start_segment(self, f: int, frame: Frame, segment: int) -> None:
        self.last_motion, self.last_linked, self.model_holds = None, f, False
        if self.tracker is not None:
            self.tracker.restart(frame)
        self._append(f, frame, segment, np.eye(4))

    def _append(self, f: int, frame: Frame, segment: int, pose: np.ndarray) -> None:
        self.descriptors.append(appearance_descriptor(frame))
        self.keyframes.append(f)
        self.segments.append(segment)
        self.poses.append(pose)
        self.window = [*self.window[-1:], frame]

    def _constant_velocity(self, gap: int) -> np.ndarray:
        """The last good relative motion scaled to a gap of ``gap`` frames (identity when there is none)."""
        if self.last_motion is None:
            return np.eye(4)
        T, last_gap = self.last_motion
        return scale_motion(T, gap / max(last_gap, 1))

    def _record(self, i: int, j: int, estimate: EdgeEstimate, kind: str) -> None:
        if estimate.success:
            r = estimate.result
            self.counts[kind] += 1
            self.edges.append(
                Edge(
                    i,
                    j,
                    r.T_a_b,
                    r.information,
                    kind,
                    estimate.refined,
                    r.confidence,
                    estimate.overlap,
                    estimate.residual,
                    estimate.method,
                )
            )
        else:
            self.counts[f"{kind}_failed"] += 1
            self.failures.append({"kind": f"{kind}_pair", "frames": [i, j], "reason": estimate.result.reason})
            logger.debug("%s pair %d-%d failed: %s", kind, i, j, estimate.result.reason)

    def _bridge(self, i: int, j: int, T: np.ndarray, reason: str) -> None:
        cfg = self.config
        sigma_r = np.radians(cfg.noise.bridge_rotation_deg)
        info = np.diag([1 / sigma_r**2] * 3 + [1 / cfg.noise.bridge_translation**2] * 3)
        self.edges.append(Edge(i, j, T, info, "bridge"))
        self.counts["bridge"] += 1
        self.failures.append(
            {"kind": "bridged", "frames": [i, j], "reason": f"bridged with constant velocity: {reason}"}
        )
        logger.warning("keyframes %d-%d: bridged with constant velocity (%s)", i, j, reason)
