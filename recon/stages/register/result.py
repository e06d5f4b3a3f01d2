"""The register stage's result: keyframes, segments, edges, initial poses, descriptors, tracked frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from recon.types import Edge


@dataclass
class RegisterResult:
    """The register stage's output.

    keyframes: (K,) frame indices, increasing. segment: (K,) segment number of each keyframe (0, 1, ...; a new
    segment starts where tracking was lost for good). initial_poses: (K, 4, 4) chained ``T_world_cam`` per
    keyframe, each segment's first keyframe at the identity. edges: successful and bridge edges.
    descriptors: (K, D) float32 appearance descriptors (``recon.descriptors.appearance_descriptor``).
    frame_status: (N,) int8 per frame: 1 usable depth, 0 no usable depth or unreadable, -1 not examined.
    tracked_frames, tracked_anchor, tracked_relative: (M,), (M,), (M, 4, 4): frames whose pose relative to keyframe
    frame ``tracked_anchor`` was measured by odometry, ``T_anchor_frame``. failures: report entries (dicts).
    counts: attempted / failed pairs per edge kind. seconds: time per part.
    """

    keyframes: np.ndarray
    segment: np.ndarray
    initial_poses: np.ndarray
    edges: list[Edge]
    descriptors: np.ndarray
    frame_status: np.ndarray
    tracked_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tracked_anchor: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    tracked_relative: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    failures: list[dict[str, Any]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def segment_keyframes(self, label: int) -> np.ndarray:
        """(K_s,) positions (into ``keyframes``) of segment ``label``'s keyframes."""
        return np.flatnonzero(np.asarray(self.segment) == label)


def frame_failures(status: np.ndarray, unreadable: dict[int, str]) -> list[dict[str, Any]]:
    """Report entries for runs of examined frames without usable depth, and for unreadable frames."""
    out: list[dict[str, Any]] = []
    bad = np.flatnonzero(status == 0)
    bad = np.array([b for b in bad if int(b) not in unreadable], dtype=np.int64)
    if len(bad):
        breaks = np.flatnonzero(np.diff(bad) > 1)
        for lo, hi in zip(np.r_[0, breaks + 1], np.r_[breaks, len(bad) - 1], strict=True):
            first, last = int(bad[lo]), int(bad[hi])
            out.append(
                {
                    "kind": "no_depth",
                    "frames": [first, last],
                    "count": last - first + 1,
                    "reason": "too few valid depth pixels to be a keyframe",
                }
            )
    for index, reason in sorted(unreadable.items()):
        out.append({"kind": "unreadable", "frames": [index, index], "reason": reason})
    return out
