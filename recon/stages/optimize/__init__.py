"""The optimize stage: one GTSAM pose graph per segment, then the pose of every frame.

``optimize_segments``: per segment a pose graph (``posegraph.optimize_pose_graph``): a prior on its first keyframe,
odometry and bridge edges trusted, skip edges and loop closures judged by the robust solver (GNC by default); then
every frame's pose: keyframes from the graph, the frames in between interpolated by timestamp between their keyframes
(linear in translation, slerp in rotation) or, where the register stage tracked them, composed with their keyframe's
optimised pose.

Poses are ``T_world_cam`` (camera-to-world, metres); each segment has its own world frame, its first keyframe at the
identity. Frames outside every segment (before the first keyframe, after the last, or in a gap where tracking was
lost) have no pose (NaN) and segment -1.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from recon.config import PoseGraphConfig
from recon.geometry import interpolate_poses
from recon.stages.loops import LoopsResult
from recon.stages.optimize.posegraph import optimize_pose_graph
from recon.stages.register import RegisterResult
from recon.types import Edge

__all__ = ["OptimizeResult", "frame_poses", "optimize_segments"]

logger = logging.getLogger(__name__)


@dataclass
class OptimizeResult:
    """Optimised poses and the verdict on every robust edge.

    keyframe_poses: (K, 4, 4) optimised ``T_world_cam`` per keyframe (each segment in its own world frame).
    frame_poses: (N, 4, 4) per frame of the sequence, NaN where a frame lies outside every segment.
    frame_segment: (N,) segment of each frame, -1 outside. main_segment: the segment covering most frames.
    loops: one dict per loop candidate: i, j, accepted (after verification and the robust solver), stage, reason.
    skip: the same for skip edges. segments: one dict per segment (frames, keyframes, solver numbers).
    """

    keyframe_poses: np.ndarray
    frame_poses: np.ndarray
    frame_segment: np.ndarray
    main_segment: int
    loops: list[dict[str, Any]] = field(default_factory=list)
    skip: list[dict[str, Any]] = field(default_factory=list)
    segments: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def main_frames(self) -> np.ndarray:
        """(M,) indices of the frames of the main segment, increasing."""
        return np.flatnonzero(self.frame_segment == self.main_segment)


def optimize_segments(
    register: RegisterResult,
    loops: LoopsResult,
    timestamps: np.ndarray,
    config: PoseGraphConfig,
) -> OptimizeResult:
    """One pose graph per segment, then every frame's pose (see the module docstring).

    timestamps: (N,) seconds of all frames of the sequence (for interpolation). Raises ValueError when the
    register result has no keyframes.
    """
    start = time.perf_counter()
    if len(register.keyframes) == 0:
        raise ValueError("no keyframes to optimise")
    keyframe_poses = np.array(register.initial_poses, dtype=np.float64, copy=True)
    loop_rows: list[dict[str, Any]] = [
        {"i": e.i, "j": e.j, "accepted": False, "stage": "verification", "reason": e.reason, "source": e.source}
        for e in loops.edges
        if not e.accepted
    ]
    skip_rows: list[dict[str, Any]] = []
    segments: list[dict[str, Any]] = []
    for label in np.unique(register.segment):
        pos = register.segment_keyframes(int(label))
        summary, rows = _optimize_one(register, loops, pos, keyframe_poses, config)
        summary["segment"] = int(label)
        segments.append(summary)
        loop_rows += [r for r in rows if r["kind"] == "loop"]
        skip_rows += [r for r in rows if r["kind"] == "skip"]
    for row in loop_rows + skip_rows:
        row.pop("kind", None)
    loop_rows.sort(key=lambda r: (r["i"], r["j"]))
    poses, frame_segment = frame_poses(register, keyframe_poses, timestamps)
    for summary in segments:
        members = np.flatnonzero(frame_segment == summary["segment"])
        summary["frames"] = [int(members[0]), int(members[-1])] if len(members) else []
        summary["frame_count"] = len(members)
    main = max(segments, key=lambda s: (s["frame_count"], -s["segment"]))["segment"]
    result = OptimizeResult(
        keyframe_poses, poses, frame_segment, int(main), loop_rows, skip_rows, segments, time.perf_counter() - start
    )
    kept = sum(r["accepted"] for r in loop_rows)
    logger.info(
        "optimised %d segment(s) in %.2f s: loops kept %d, rejected %d",
        len(segments),
        result.seconds,
        kept,
        len(loop_rows) - kept,
    )
    return result


def _optimize_one(
    register: RegisterResult,
    loops: LoopsResult,
    positions: np.ndarray,
    keyframe_poses: np.ndarray,
    config: PoseGraphConfig,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Optimise the segment whose keyframes are at ``positions`` in place in ``keyframe_poses``.

    Returns the segment's summary and one row per robust edge (skip edges and accepted loops) with its verdict.
    """
    node = {int(register.keyframes[p]): k for k, p in enumerate(positions)}
    edges: list[Edge] = []
    sources: list[str] = []
    for e in [*register.edges, *loops.accepted]:
        if e.i in node and e.j in node:
            edges.append(Edge(node[e.i], node[e.j], e.T_i_j, e.information, e.kind))
            sources.append(getattr(e, "source", ""))
    summary: dict[str, Any] = {"keyframes": len(positions), "edges": len(edges)}
    if len(positions) < 2:
        return summary, []
    result = optimize_pose_graph(keyframe_poses[positions], edges, config)
    keyframe_poses[positions] = result.poses
    summary.update(
        iterations=result.iterations,
        initial_error=result.initial_error,
        final_error=result.final_error,
        seconds=result.seconds,
        method=result.method,
    )
    rows = []
    for k, (edge, source) in enumerate(zip(edges, sources, strict=True)):
        if not edge.trusted:
            i, j = int(register.keyframes[positions[edge.i]]), int(register.keyframes[positions[edge.j]])
            kept = bool(result.edge_inlier[k])
            weight = float(result.edge_weight[k])
            reason = "" if kept else f"rejected by the robust pose graph ({result.method}, weight {weight:.3f})"
            if not config.include_loops:
                reason = "" if kept else "loops left out (optimize.include_loops=false)"
            row = {"i": i, "j": j, "accepted": kept, "stage": "optimize", "weight": weight, "reason": reason}
            rows.append({**row, "kind": edge.kind, **({"source": source} if edge.kind == "loop" else {})})
    return summary, rows


def frame_poses(
    register: RegisterResult, keyframe_poses: np.ndarray, timestamps: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) ``T_world_cam`` of every frame and (N,) its segment (-1 and NaN poses outside every segment).

    Frames from a segment's first to its last keyframe belong to it. Keyframes keep their optimised pose;
    a frame the register stage tracked by odometry gets ``pose(anchor) @ T_anchor_frame``; any other frame is
    interpolated by timestamp between the optimised poses of the keyframes around it.
    """
    n = len(timestamps)
    poses = np.full((n, 4, 4), np.nan)
    segment = np.full(n, -1, dtype=np.int64)
    keyframes = np.asarray(register.keyframes, dtype=np.int64)
    position = {int(f): p for p, f in enumerate(keyframes)}
    for label in np.unique(register.segment):
        pos = register.segment_keyframes(int(label))
        ks = keyframes[pos]
        members = np.arange(ks[0], ks[-1] + 1)
        segment[members] = int(label)
        if len(ks) == 1:
            poses[members] = keyframe_poses[pos[0]]
            continue
        poses[members] = interpolate_poses(
            np.asarray(timestamps)[ks], keyframe_poses[pos], np.asarray(timestamps)[members]
        )
    for f, anchor, T in zip(register.tracked_frames, register.tracked_anchor, register.tracked_relative, strict=True):
        p = position.get(int(anchor))
        if p is not None and segment[int(f)] == register.segment[p]:
            poses[int(f)] = keyframe_poses[p] @ T
    poses[keyframes] = keyframe_poses
    return poses, segment
