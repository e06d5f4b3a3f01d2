"""The loops stage: loop-closure candidates per segment, near-duplicates suppressed, each verified.

``detect_loops`` scores candidates (``candidates.score_candidates``: appearance descriptors and proximity in the
chained estimate) within each segment (segments have unrelated world frames), suppresses near-duplicates
(``suppress_neighbours``), and verifies at most ``candidates.candidate_budget`` of them (``loops.max_candidates``,
and ``loops.candidates_per_keyframe`` per keyframe; ``verify.verify_candidates``: registration by the register
stage's refined method and the one geometric check).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from recon.config import CheckConfig, LoopConfig
from recon.framecache import FrameGetter
from recon.pairwise.base import PairwiseMethod
from recon.stages.loops.candidates import LoopCandidate, candidate_budget, score_candidates
from recon.stages.loops.verify import LoopEdge, verify_candidates
from recon.stages.register import RegisterResult

__all__ = ["LoopEdge", "LoopsResult", "detect_loops", "loops_need_fallback", "suppress_neighbours"]


@dataclass
class LoopsResult:
    """Every verified loop candidate (accepted or not) of every segment, and the number of candidates."""

    edges: list[LoopEdge] = field(default_factory=list)
    candidates: int = 0
    seconds: float = 0.0

    @property
    def accepted(self) -> list[LoopEdge]:
        return [e for e in self.edges if e.accepted]


SPARSE_FRAME_INTERVAL_S = 0.1
"""``loops.fallback=auto``: a recording whose frames are at least this far apart (median, seconds: 10 fps or fewer)
is keyframe-only. 30 fps video is 0.033 s (where the fallback was measured to cost), the keyframe-only captures
``recon`` is for about 0.7 s; RedKitchen every 5th frame (0.17 s) gained from it too."""


def loops_need_fallback(timestamps: np.ndarray, mode: str) -> bool:
    """Whether loop candidates are verified with the register stage's fallback method too (``loops.fallback``):
    ``always``, ``never``, or ``auto``: for a keyframe-only recording (``timestamps``: (N,) seconds of the frames
    reconstructed, their median gap at least ``SPARSE_FRAME_INTERVAL_S``), whose keyframes are registered pair by
    pair and drift, so that its loops correct most of the trajectory: RedKitchen every 5th, 10th and 20th frame,
    upright and rolled, ATE 5-23% lower with it. Not for video: at full rate the fallback's extra loops (61 -> 82
    kept) cost the kitchen 7 s and 0.1 cm, and a rolled SUN3D clip 0.4 cm (``pipelines/robustness/README.md``)."""
    if mode != "auto":
        return mode == "always"
    gaps = np.diff(np.asarray(timestamps, dtype=np.float64))
    return len(gaps) > 0 and float(np.median(gaps)) >= SPARSE_FRAME_INTERVAL_S


def detect_loops(
    frames: FrameGetter,
    register: RegisterResult,
    method: PairwiseMethod,
    config: LoopConfig,
    check: CheckConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> LoopsResult:
    """Loop closures within each segment of ``register``, verified with ``method`` (points of j into i) and the
    geometric check ``check`` (``register.check``; the refined method of the register stage checks its own).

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
        candidates += suppress_neighbours(ranked, max(config.min_keyframe_gap // 2, 1), register.keyframes[pos])
    budget = candidate_budget(len(register.keyframes), config)
    if budget > 0:
        candidates = candidates[:budget]
    edges = verify_candidates(
        frames, candidates, method, register.initial_poses, config, check, register.keyframes, progress
    )
    return LoopsResult(edges, len(candidates), time.perf_counter() - start)


def suppress_neighbours(
    candidates: list[LoopCandidate], radius: int, keyframes: np.ndarray | None = None
) -> list[LoopCandidate]:
    """Drop each candidate (i, j) that lies within ``radius`` keyframes (in both i and j) of a better-ranked one.

    Neighbouring keyframe pairs close the same loop: verifying all of them costs a registration each and
    adds little. candidates: best first. keyframes: the increasing frame indices of the keyframes that i and j
    are among (None: i and j count keyframes themselves). Returns the survivors in their order.
    """

    def order(frame: int) -> int:
        return frame if keyframes is None else int(np.searchsorted(keyframes, frame))

    kept: list[tuple[int, int]] = []
    out: list[LoopCandidate] = []
    for c in candidates:
        i, j = order(c.i), order(c.j)
        if all(abs(i - a) >= radius or abs(j - b) >= radius for a, b in kept):
            kept.append((i, j))
            out.append(c)
    return out
