"""The register stage: keyframes, pairwise edges between them, and the motion of the frames in between.

``register_sequence`` picks keyframes (``keyframes.KeyframeSelector``: by default at a spacing that follows the
motion measured by the last keyframe pair; or every N frames, or when the motion tracked by RGB-D odometry since the
last one is large enough), registers each keyframe to the previous one (and, optionally, to
the one before that: skip edges) with a pairwise method wrapped in ``recon.pairwise.refined.RefinedRegistration``
(Open3D refinement, the geometric check; where the base pose fails, the constant-velocity guess refined instead), and
chains them (``builder.GraphBuilder``). A pair that fails is bridged by a weak constant-velocity edge; a long run of
failures ends a segment. On long sequences the frames between keyframes are tracked against a TSDF model
(``tracking``). The result (``result.RegisterResult``) holds the keyframes, the edges with their information
matrices, the chained initial poses, an appearance descriptor per keyframe (for loop candidates) and, where
tracked, each non-keyframe's pose relative to its keyframe.

Conventions (``recon.types``): poses are ``T_world_cam`` (camera-to-world, metres); an edge ``T_i_j`` maps
points of camera j into camera i; information matrices are (6, 6), ordered (rotation, translation), for a
perturbation on the left of the pose.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from recon.config import RegisterConfig
from recon.framecache import FrameGetter
from recon.pairwise.base import PairwiseMethod
from recon.pairwise.refined import RefinedRegistration
from recon.stages.register.builder import GraphBuilder
from recon.stages.register.keyframes import KeyframeSelector
from recon.stages.register.result import RegisterResult, frame_failures
from recon.stages.register.tracking import track_between

__all__ = ["RegisterResult", "register_sequence"]

logger = logging.getLogger(__name__)

ProgressCallback = Callable[[int, int], None]


def register_sequence(
    frames: FrameGetter,
    timestamps: np.ndarray,
    method: PairwiseMethod,
    config: RegisterConfig,
    progress: ProgressCallback | None = None,
    fallback: PairwiseMethod | None = None,
) -> RegisterResult:
    """Keyframes, edges between them and initial poses for a sequence of ``len(timestamps)`` frames.

    frames: frame index -> ``Frame`` (None where unreadable); called in increasing order except for the
    keyframes re-read by ``intermediate="odometry"``, so a small LRU cache (``FrameCache``) decodes each
    frame once. timestamps: (N,) seconds. method: the base pairwise method (wrapped in
    ``RefinedRegistration`` here, with ``fallback`` for the pairs whose first pose fails). Raises nothing for bad
    frames: they are reported in ``failures``; ``keyframes`` is empty when no frame has usable depth (the caller
    decides whether that is an error).
    """
    start = time.perf_counter()
    n = len(timestamps)
    refined = RefinedRegistration(method, config, fallback, by_surface=True)
    selector = KeyframeSelector(frames, n, config)
    track_model = config.tracking.enabled and config.refine.enabled and n >= config.tracking.min_sequence_frames
    builder = GraphBuilder(refined, config, frames, track_model)
    for f, frame in selector:
        if not builder.add(f, frame, selector.accepts):
            builder.counts["keyframes_refused"] += 1
            continue
        if builder.last_pair is not None:
            selector.observe(*builder.last_pair)
            builder.last_pair = None
        if progress is not None:
            progress(f + 1, n)
    seconds = {"keyframes_and_edges": time.perf_counter() - start}
    tracked = {**selector.tracked, **builder.tracked}
    if config.intermediate == "odometry" and config.keyframes.policy != "motion":
        t0 = time.perf_counter()
        between = track_between(frames, builder.keyframes, builder.segments, builder.poses, config, set(tracked))
        builder.counts["odometry_tracked"] = len(between)
        tracked.update(between)
        seconds["intermediate_odometry"] = time.perf_counter() - t0
    # A frame tracked against a keyframe of a later segment cannot exist; keep only anchors that are keyframes.
    keyset = set(builder.keyframes)
    tracked = {f: v for f, v in sorted(tracked.items()) if v[0] in keyset}
    failures = frame_failures(selector.status, getattr(frames, "unreadable", {})) + builder.failures
    result = RegisterResult(
        keyframes=np.array(builder.keyframes, dtype=np.int64),
        segment=np.array(builder.segments, dtype=np.int64),
        initial_poses=np.array(builder.poses, dtype=np.float64).reshape(-1, 4, 4),
        edges=builder.edges,
        descriptors=np.array(builder.descriptors, dtype=np.float32) if builder.descriptors else np.zeros((0, 0)),
        frame_status=selector.status,
        tracked_frames=np.array(list(tracked), dtype=np.int64),
        tracked_anchor=np.array([v[0] for v in tracked.values()], dtype=np.int64),
        tracked_relative=np.array([v[1] for v in tracked.values()], dtype=np.float64).reshape(-1, 4, 4),
        failures=failures,
        counts=builder.counts,
        seconds={**seconds, "total": time.perf_counter() - start},
    )
    logger.info(
        "registered %d frames: %d keyframes in %d segment(s), %d edges (%d bridges), %d failures, %.1f s",
        n,
        len(result.keyframes),
        len(set(builder.segments)),
        len(result.edges),
        builder.counts.get("bridge", 0),
        len(failures),
        result.seconds["total"],
    )
    return result
