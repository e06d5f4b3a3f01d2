"""Tracking the frames between keyframes: against a TSDF model of the frames before them (``register.tracking``),
or by RGB-D odometry to their keyframe (``register.intermediate=odometry``)."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from recon.config import RegisterConfig, uses_color
from recon.framecache import FrameGetter, valid_depth_pixels
from recon.geometry import invert_pose, scale_motion
from recon.odometry import refine_pose, subsample_frame
from recon.tsdf import TsdfVolume
from recon.types import Frame, Intrinsics

logger = logging.getLogger(__name__)

_MODEL_MIN_COVERAGE = 0.5
"""Frame-to-model tracking needs the model's ray cast to cover this fraction of the frame's valid depth."""

_OCCLUDER_MARGIN_M = 0.1
"""A frame pixel this much nearer than the model's surface there sees something the model does not hold (a person
walking by, before the room): it is left out of the tracking and of the model."""

_MAX_OCCLUDER_SHARE = 0.4
"""More of the frame's valid depth than this in front of the model is a bad guess, not someone walking by: the
frame is tracked whole, as without the rule."""


class ModelTracker:
    """Frame-to-model tracking (``register.tracking``): a TSDF (``recon.tsdf.TsdfVolume``) of the frames
    tracked since the model last (re)started, in the model's own world frame (that first frame's camera).

    ``pose`` is the last keyframe's pose in that frame. Frames are fused and ray cast at
    ``tracking.width`` and tracked by ``refine_pose`` with ``tracking.method`` and the tighter
    ``tracking.depth_outlier``. Only accepted poses are fused (every ``tracking.fuse_every``-th once the model is
    mature), so a wrong pose never enters the model; what is in front of the model's surface
    (``_without_occluders``: a person walking by) is neither tracked nor fused.
    """

    def __init__(self, config: RegisterConfig) -> None:
        self.config = config
        self.volume: TsdfVolume | None = None
        self.pose = np.eye(4)
        self._unfused = 0
        """Frames tracked since the last one fused (``tracking.fuse_every``)."""
        self.last_view: np.ndarray | None = None
        """The model's depth as the last tracked frame saw it (its ray cast): what lies behind a passer-by."""
        self.colored = uses_color(config.tracking.method)
        """Whether the model stores colour: only where ``tracking.method`` reads it."""

    @property
    def mature(self) -> bool:
        """Whether the model holds ``tracking.min_frames`` frames, so that its poses are used."""
        return self.volume is not None and self.volume.frames_integrated >= self.config.tracking.min_frames

    def restart(self, frame: Frame) -> None:
        """A new model holding only ``frame``, at the identity."""
        track = self.config.tracking
        self.volume = TsdfVolume(
            track.voxel_size, track.trunc_voxel_multiplier, 0.0, self.config.refine.depth_max, color=self.colored
        )
        self.pose = np.eye(4)
        color, depth, intr = self._view(frame)
        self.volume.integrate(color, depth, self.pose, intr)
        self._unfused = 0
        self.last_view = depth

    def track(self, frame: Frame, T_model_guess: np.ndarray) -> np.ndarray | None:
        """``frame``'s pose in the model frame, tracked against the model ray cast at ``T_model_guess``, and fused;
        None (nothing fused) when the cast covers too little of the frame or the odometry is not accepted
        (``refine_pose``'s fitness and ``refine.max_*`` bounds)."""
        assert self.volume is not None and self.last_view is not None
        cfg = self.config
        color, depth, intr = self._view(frame)
        weight = min(cfg.tracking.weight_threshold, float(self.volume.frames_integrated))
        # The cast only reaches the blocks near the frustum's depth: behind someone in front of the room, the room is
        # where the last frame's view of the model had it.
        frustum = _behind_occluders(depth, self.last_view)
        model_color, model_depth = self.volume.ray_cast(T_model_guess, intr, frustum, weight)
        self.last_view = model_depth
        depth = _without_occluders(depth, model_depth)
        # The fitness counts the frame's pixels with a match; the model's view may cover less of the frame (parts
        # not yet fused), which lowers the fitness a correct pose reaches in proportion.
        coverage = min(1.0, np.count_nonzero(model_depth) / max(np.count_nonzero(depth), 1))
        if coverage < _MODEL_MIN_COVERAGE:
            logger.debug("frame %d: frame-to-model tracking not used: model coverage %.2f", frame.index, coverage)
            return None
        model_view = Frame(-1, frame.timestamp, model_color, model_depth, intr)
        view = Frame(frame.index, frame.timestamp, color, depth, intr)
        track_cfg = replace(
            cfg.refine,
            method=cfg.tracking.method,
            width=cfg.tracking.width,
            iterations=cfg.tracking.iterations,
            min_fitness=cfg.refine.min_fitness * coverage,
            depth_outlier=cfg.tracking.depth_outlier,
            depth_huber=cfg.tracking.depth_outlier / 2,
        )
        ref = refine_pose(model_view, view, np.eye(4), track_cfg)
        if not ref.accepted:
            logger.debug("frame %d: frame-to-model tracking not used: %s", frame.index, ref.reason)
            return None
        T_model = T_model_guess @ ref.T_a_b
        self._unfused += 1
        if not self.mature or self._unfused >= cfg.tracking.fuse_every:
            self.volume.integrate(color, depth, T_model, intr)
            self._unfused = 0
        return T_model

    def _view(self, frame: Frame) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
        """(colour, depth, intrinsics) of ``frame`` at the tracking's resolution (``subsample_frame``)."""
        cfg = self.config
        return subsample_frame(frame, min(1.0, cfg.tracking.width / frame.depth.shape[1]), cfg.refine.depth_max)


def _behind_occluders(depth: np.ndarray, last_view: np.ndarray) -> np.ndarray:
    """``depth`` (H, W) metres where ``last_view`` (the model's depth at the last frame, nearly the same view) is not
    farther by more than ``_OCCLUDER_MARGIN_M``; ``last_view`` where it is (the room behind someone walking by)."""
    behind = last_view > np.where(depth > 0, depth, np.inf) + _OCCLUDER_MARGIN_M
    return np.where(behind, last_view, depth).astype(depth.dtype)


def _without_occluders(depth: np.ndarray, model_depth: np.ndarray) -> np.ndarray:
    """``depth`` (H, W) metres with the pixels in front of the model's ray cast ``model_depth`` (same view; 0 where
    empty) by more than ``_OCCLUDER_MARGIN_M`` set to 0, unless they are more than ``_MAX_OCCLUDER_SHARE`` of it.

    Someone walking between the camera and the room covers the room the model holds; tracked whole, those pixels
    have no match, lower the fitness below its threshold and send the frame to the pairwise methods, which may
    follow the walker (and fused, they would leave a ghost in the model)."""
    occluding = (depth > 0) & (model_depth > 0) & (depth < model_depth - _OCCLUDER_MARGIN_M)
    if not occluding.any() or occluding.sum() > _MAX_OCCLUDER_SHARE * np.count_nonzero(depth):
        return depth
    return np.where(occluding, 0.0, depth).astype(depth.dtype)


def track_between(
    frames: FrameGetter,
    keyframes: list[int],
    segments: list[int],
    poses: list[np.ndarray],
    config: RegisterConfig,
    skip: set[int],
) -> dict[int, tuple[int, np.ndarray]]:
    """``T_k_f`` by RGB-D odometry for the frames f between consecutive keyframes k, k' of a segment, except
    those in ``skip`` (already tracked against the model, which is the better estimate).

    keyframes, segments, poses: per keyframe its frame index, segment and chained ``T_world_cam`` (4, 4).

    Each odometry starts from the chained relative pose T_k_k' interpolated at f's position (so a fast
    motion still starts near the answer); frames whose refinement is rejected are left to interpolation.
    """
    out: dict[int, tuple[int, np.ndarray]] = {}
    ks, segs = keyframes, segments
    for p in range(len(ks) - 1):
        if segs[p] != segs[p + 1] or ks[p + 1] - ks[p] < 2:
            continue
        key = frames(ks[p])
        if key is None:
            continue
        T_k_next = invert_pose(poses[p]) @ poses[p + 1]
        for f in range(ks[p] + 1, ks[p + 1]):
            if f in skip:
                continue
            frame = frames(f)
            if valid_depth_pixels(frame) < config.keyframes.min_depth_pixels:
                continue
            assert frame is not None
            init = scale_motion(T_k_next, (f - ks[p]) / (ks[p + 1] - ks[p]))
            ref = refine_pose(key, frame, init, config.refine)
            if ref.accepted:
                out[f] = (ks[p], ref.T_a_b)
    return out
