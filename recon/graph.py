"""The loops and optimize stages over the register stage's keyframes, and the pose of every frame.

- ``detect_loops``: loop-closure candidates per segment (``recon.loops.score_candidates``: appearance
  descriptors and proximity in the chained estimate), near-duplicates suppressed (``suppress_neighbours``),
  then at most ``loops.max_candidates`` verified by registration (the same refined pairwise method as the
  odometry edges) and the depth-overlap check (``recon.loops.verify_candidates``).
- ``optimize_segments``: one GTSAM pose graph per segment (``recon.posegraph.optimize_pose_graph``): a prior
  on its first keyframe, odometry and bridge edges as trusted, skip edges and loop closures as robust
  (GNC by default), then the pose of every frame of the segment: keyframes from the graph, the frames in
  between interpolated by timestamp between their keyframes (linear in translation, slerp in rotation),
  or, where the register stage tracked them by odometry, composed with their keyframe's optimised pose.

Poses are ``T_world_cam`` (camera-to-world, metres); each segment has its own world frame, its first
keyframe at the identity. Frames outside every segment (before the first keyframe, after the last, or in
a gap where tracking was lost) have no pose (NaN) and segment -1.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from recon.config import LoopConfig, PoseGraphConfig
from recon.geometry import interpolate_poses
from recon.loops import LoopCandidate, LoopEdge, score_candidates, verify_candidates
from recon.pairwise.base import PairwiseMethod
from recon.posegraph import PoseEdge, optimize_pose_graph
from recon.register import FrameGetter, RegisterResult

__all__ = [
    "LoopsResult",
    "OptimizeResult",
    "detect_loops",
    "frame_poses",
    "optimize_segments",
    "suppress_neighbours",
]

logger = logging.getLogger(__name__)

_GRAPH_KIND = {"odometry": "odometry", "bridge": "bridge", "skip": "loop", "loop": "loop"}
"""Register/loop edge origin -> posegraph kind: skip edges are judged by the robust solver like loops."""


# ------------------------------------------------------------------------------------------------ loops


@dataclass
class LoopsResult:
    """Every verified loop candidate (accepted or not) of every segment, and the number of candidates."""

    edges: list[LoopEdge] = field(default_factory=list)
    candidates: int = 0
    seconds: float = 0.0

    @property
    def accepted(self) -> list[LoopEdge]:
        return [e for e in self.edges if e.accepted]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "i": np.array([e.i for e in self.edges], dtype=np.int64),
            "j": np.array([e.j for e in self.edges], dtype=np.int64),
            "T_i_j": np.array([e.T_i_j for e in self.edges], dtype=np.float64).reshape(-1, 4, 4),
            "information": np.array([e.information for e in self.edges], dtype=np.float64).reshape(-1, 6, 6),
            "accepted": np.array([e.accepted for e in self.edges], dtype=bool),
        }

    def to_meta(self) -> dict[str, Any]:
        return {"candidates": self.candidates, "seconds": self.seconds, "edges": [e.summary() for e in self.edges]}

    @classmethod
    def from_record(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> LoopsResult:
        edges = []
        for k, summary in enumerate(meta.get("edges", [])):
            nan = float("nan")
            edges.append(
                LoopEdge(
                    i=int(arrays["i"][k]),
                    j=int(arrays["j"][k]),
                    T_i_j=arrays["T_i_j"][k],
                    information=arrays["information"][k],
                    accepted=bool(arrays["accepted"][k]),
                    reason=str(summary.get("reason", "")),
                    confidence=float(summary.get("confidence") or 0.0),
                    overlap=_num(summary.get("overlap"), nan),
                    residual=_num(summary.get("residual"), nan),
                    source=str(summary.get("source", "")),
                    seconds=float(summary.get("seconds") or 0.0),
                    estimate_translation=_num(summary.get("estimate_translation"), nan),
                    estimate_rotation=_num(summary.get("estimate_rotation"), nan),
                )
            )
        return cls(edges, int(meta.get("candidates", len(edges))), float(meta.get("seconds", 0.0)))


def _num(value: Any, default: float) -> float:
    """JSON null (a non-finite float on the way out) back to ``default``."""
    return default if value is None else float(value)


def detect_loops(
    frames: FrameGetter,
    register: RegisterResult,
    method: PairwiseMethod,
    config: LoopConfig,
    progress: Callable[[int, int], None] | None = None,
) -> LoopsResult:
    """Loop closures within each segment of ``register``, verified with ``method`` (points of j into i).

    Candidates come from ``register.descriptors`` and the chained ``register.initial_poses`` (segments have
    unrelated world frames, so pairs never cross segments). Returns every verified candidate.
    """
    start = time.perf_counter()
    if not config.enabled or len(register.keyframes) < 2:
        return LoopsResult(seconds=time.perf_counter() - start)
    uncapped = dataclasses.replace(config, max_candidates=0)
    candidates: list[LoopCandidate] = []
    for label in np.unique(register.segment):
        pos = register.segment_keyframes(int(label))
        if len(pos) < 2:
            continue
        ranked = score_candidates(
            register.descriptors[pos], register.initial_poses[pos], register.keyframes[pos], uncapped
        )
        candidates += suppress_neighbours(ranked, max(config.min_frame_gap // 2, 1))
    if config.max_candidates > 0:
        candidates = candidates[: config.max_candidates]
    edges = verify_candidates(
        frames, candidates, method, register.initial_poses, config, keyframe_ids=register.keyframes, progress=progress
    )
    return LoopsResult(edges, len(candidates), time.perf_counter() - start)


def suppress_neighbours(candidates: list[LoopCandidate], radius: int) -> list[LoopCandidate]:
    """Drop each candidate (i, j) that lies within ``radius`` frames (in both i and j) of a better-ranked one.

    Neighbouring keyframe pairs close the same loop: verifying all of them costs a registration each and
    adds little. candidates: best first. Returns the survivors in their order.
    """
    kept: list[LoopCandidate] = []
    for c in candidates:
        if all(abs(c.i - k.i) >= radius or abs(c.j - k.j) >= radius for k in kept):
            kept.append(c)
    return kept


# --------------------------------------------------------------------------------------------- optimize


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

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "keyframe_poses": self.keyframe_poses,
            "frame_poses": self.frame_poses,
            "frame_segment": self.frame_segment,
        }

    def to_meta(self) -> dict[str, Any]:
        return {
            "main_segment": self.main_segment,
            "loops": self.loops,
            "skip": self.skip,
            "segments": self.segments,
            "seconds": self.seconds,
        }

    @classmethod
    def from_record(cls, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> OptimizeResult:
        return cls(
            keyframe_poses=arrays["keyframe_poses"],
            frame_poses=arrays["frame_poses"],
            frame_segment=arrays["frame_segment"],
            main_segment=int(meta["main_segment"]),
            loops=list(meta.get("loops", [])),
            skip=list(meta.get("skip", [])),
            segments=list(meta.get("segments", [])),
            seconds=float(meta.get("seconds", 0.0)),
        )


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
        loop_rows += [r for r in rows if r["origin"] == "loop"]
        skip_rows += [r for r in rows if r["origin"] == "skip"]
    for row in loop_rows + skip_rows:
        row.pop("origin", None)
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
    edges: list[PoseEdge] = []
    origins: list[tuple[str, int, int, str]] = []
    for e in register.edges:
        if e.i in node and e.j in node:
            edges.append(PoseEdge(node[e.i], node[e.j], e.T_i_j, e.information, _GRAPH_KIND[e.origin]))
            origins.append((e.origin, e.i, e.j, ""))
    for e in loops.accepted:
        if e.i in node and e.j in node:
            edges.append(PoseEdge(node[e.i], node[e.j], e.T_i_j, e.information, "loop"))
            origins.append(("loop", e.i, e.j, e.source))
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
    for k, (origin, i, j, source) in enumerate(origins):
        if origin in ("skip", "loop"):
            kept = bool(result.edge_inlier[k])
            weight = float(result.edge_weight[k])
            reason = "" if kept else f"rejected by the robust pose graph ({result.method}, weight {weight:.3f})"
            if not config.include_loops:
                reason = "" if kept else "loops left out (optimize.include_loops=false)"
            row = {"i": i, "j": j, "accepted": kept, "stage": "optimize", "weight": weight, "reason": reason}
            rows.append({**row, "origin": origin, **({"source": source} if origin == "loop" else {})})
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
