"""Loop verification: register each candidate and keep it only when its pose is confident and geometrically sound.

Each candidate (i, j) is registered (``method.register(frame_i, frame_j)``, in batches) and judged once by the one
geometric check (``recon.check``, ``register.check``): frame j's depth, moved into frame i by ``T_i_j``, must mostly
land on agreeing depth. A method that checks its own poses (``RefinedRegistration.estimate_many``) has already run
the check, so its verdict is used as it is. Every candidate comes back as a ``LoopEdge``, kept or not, with the
reason, for the report.

Poses follow ``recon.types``: ``T_world_cam`` camera-to-world, ``T_i_j`` maps points of camera j into camera i,
information (6, 6) ordered (rotation, translation) for a left perturbation.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from recon.check import GeometricCheck, OverlapResult, positive_definite
from recon.config import CheckConfig, LoopConfig
from recon.framecache import FrameCache
from recon.geometry import invert_pose, relative_pose, rotation_angle_deg
from recon.pairwise.base import PairwiseMethod, correspondence_information, register_many
from recon.stages.loops.candidates import LoopCandidate
from recon.types import Edge, Frame, PairResult, Sequence

logger = logging.getLogger(__name__)

FrameSource = Sequence | Callable[[int], Frame]
"""Where verification gets frames: a ``Sequence`` (indexed by frame index) or a function of the frame index."""


@dataclass
class LoopEdge(Edge):
    """A verified loop-closure candidate between frames i < j (an ``Edge`` of kind ``loop``), kept or not.

    T_i_j is the identity when registration failed. information: the method's own when positive definite, else
    from the depth-overlap correspondences (zeros when neither is). overlap, residual: the geometric check's (NaN
    when registration failed). accepted: it passed every check; reason: why not ('' when accepted). source: the
    candidate's (``LoopCandidate.source``, '' when given as a bare pair). seconds: registration plus checks.
    estimate_translation (metres), estimate_rotation (degrees): how far ``T_i_j`` is from the relative pose of the
    current estimate (NaN without poses).
    """

    kind: str = "loop"
    overlap: float = float("nan")
    accepted: bool = False
    reason: str = ""
    source: str = ""
    seconds: float = 0.0
    estimate_translation: float = float("nan")
    estimate_rotation: float = float("nan")

    def summary(self) -> dict[str, Any]:
        """A flat, JSON-friendly dict of the scalars (no matrices), for the report's loop table."""
        keys = ("i", "j", "accepted", "reason", "source", "confidence", "overlap", "residual", "seconds")
        return {k: getattr(self, k) for k in (*keys, "estimate_translation", "estimate_rotation")}


@dataclass
class _Verdict:
    """A registered candidate's pose and the geometric check's verdict on it."""

    result: PairResult
    overlap: OverlapResult | None = None
    """The check's agreement where this stage ran it (None: the method checked its own pose)."""
    overlap_fraction: float = float("nan")
    residual: float = float("nan")
    problem: str = ""
    """Why the pose fails the check ('' when it passes, or when the method checked it)."""
    method: str = ""
    """Whose pose it is (``RefinedRegistration``'s ``EdgeEstimate.method``; '' for another method)."""
    refined: bool = False
    """The refinement was accepted (``EdgeEstimate.refined``; False for a method that does not refine)."""


def verify_candidates(
    frames: FrameSource,
    candidates: Iterable[tuple[int, int] | LoopCandidate],
    method: PairwiseMethod,
    poses: np.ndarray | None,
    config: LoopConfig,
    check: CheckConfig | None = None,
    keyframe_ids: np.ndarray | list[int] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[LoopEdge]:
    """Register each candidate (i, j) and keep it only if the pose passes every check.

    frames: a ``Sequence`` or a function returning the ``Frame`` of a frame index. candidates: (i, j)
    frame-index pairs or ``LoopCandidate`` s; each is registered as ``method.register(frame_i, frame_j)``
    (through ``register_many`` in batches of ``config.batch_size``). poses: (N, 4, 4) current
    ``T_world_cam`` estimate of the frames in ``keyframe_ids`` (None: indexed by frame index), or None;
    it feeds the estimate-disagreement numbers and their optional thresholds and, with
    ``config.guess_from_estimate``, the guesses of a method that takes them. check: the geometric check's
    settings (``register.check``; defaults when None) for a method that does not check its own poses. Returns one
    ``LoopEdge`` per candidate, in order; ``accepted`` ones are the loops for the pose graph.

    Checks: success, ``confidence >= min_confidence``, the geometric check, and, where set, the disagreement
    with the current estimate.
    """
    items = [c if isinstance(c, LoopCandidate) else LoopCandidate(int(c[0]), int(c[1]), "") for c in candidates]
    lookup = _pose_lookup(poses, keyframe_ids)
    get = FrameCache(frames).require if isinstance(frames, Sequence) else frames
    geometric = GeometricCheck(check if check is not None else CheckConfig())
    edges: list[LoopEdge] = []
    step = max(int(config.batch_size), 1)
    for start in range(0, len(items), step):
        batch = items[start : start + step]
        pairs = [(get(c.i), get(c.j)) for c in batch]
        t0 = time.perf_counter()
        verdicts = _register_batch(method, pairs, batch, lookup, config, geometric)
        batch_seconds = (time.perf_counter() - t0) / len(batch)
        for cand, verdict in zip(batch, verdicts, strict=True):
            edges.append(_loop_edge(cand, verdict, lookup, config, batch_seconds))
        if progress is not None:
            progress(len(edges), len(items))
    _log_summary(edges)
    return edges


def _register_batch(
    method: PairwiseMethod,
    pairs: list[tuple[Frame, Frame]],
    batch: list[LoopCandidate],
    lookup: Callable[[int], np.ndarray | None],
    config: LoopConfig,
    check: GeometricCheck,
) -> list[_Verdict]:
    """Register and check the pairs.

    With a method that takes guesses and checks its own poses (``RefinedRegistration``) and
    ``config.guess_from_estimate``, the current estimate's relative pose of each candidate is refined and checked
    first (``estimate_from_guess``): a loop within the refinement's reach of the estimate needs no pairwise
    method (the kitchen: 46 of its 101 candidates, all kept; the stage 16.5 -> 10.7 s); the method's pose
    (``estimate_many``) is taken where that fails. Its check is not repeated. Any other method's poses are checked
    here.
    """
    estimate_many = getattr(method, "estimate_many", None)
    if not callable(estimate_many):
        verdicts = []
        for (fi, fj), result in zip(pairs, register_many(method, pairs), strict=True):
            if not result.success:
                verdicts.append(_Verdict(result))
                continue
            ov, problem = check(fi, fj, result.T_a_b)
            verdicts.append(_Verdict(result, ov, ov.overlap, ov.residual, problem))
        return verdicts
    inits: list[np.ndarray | None] = [None] * len(batch)
    if config.guess_from_estimate:
        for k, cand in enumerate(batch):
            pose_i, pose_j = lookup(cand.i), lookup(cand.j)
            inits[k] = relative_pose(pose_i, pose_j) if pose_i is not None and pose_j is not None else None
    from_guess = getattr(method, "estimate_from_guess", None)
    estimates = [
        from_guess(a, b, init) if callable(from_guess) and init is not None else None
        for (a, b), init in zip(pairs, inits, strict=True)
    ]
    rest = [k for k, e in enumerate(estimates) if e is None]
    retry = [None if callable(from_guess) else inits[k] for k in rest]  # a guess refined above is not tried again
    if rest:
        for k, e in zip(rest, estimate_many([pairs[k] for k in rest], retry), strict=True):
            estimates[k] = e
    return [
        _Verdict(e.result, None, e.overlap, e.residual, method=e.method, refined=e.refined)
        for e in estimates
        if e is not None
    ]


def _loop_edge(
    cand: LoopCandidate,
    verdict: _Verdict,
    lookup: Callable[[int], np.ndarray | None],
    config: LoopConfig,
    register_seconds: float,
) -> LoopEdge:
    """The ``LoopEdge`` of one registered candidate, with every failed check listed in ``reason``."""
    t0 = time.perf_counter()
    result = verdict.result
    seconds = result.seconds if result.seconds > 0 else register_seconds
    if not result.success:
        reason = f"registration failed: {result.reason}"
        return LoopEdge(cand.i, cand.j, np.eye(4), np.zeros((6, 6)), reason=reason, source=cand.source, seconds=seconds)
    T = np.asarray(result.T_a_b, dtype=np.float64)
    d_t, d_r = _estimate_disagreement(T, lookup(cand.i), lookup(cand.j))
    failed = []
    if result.confidence < config.min_confidence:
        failed.append(f"confidence {result.confidence:.3f} < {config.min_confidence}")
    if verdict.problem:
        failed.append(verdict.problem)
    if config.max_estimate_translation > 0 and d_t > config.max_estimate_translation:
        failed.append(f"{d_t:.3f} m from the estimate > {config.max_estimate_translation}")
    if config.max_estimate_rotation_deg > 0 and d_r > config.max_estimate_rotation_deg:
        failed.append(f"{d_r:.2f} deg from the estimate > {config.max_estimate_rotation_deg}")
    return LoopEdge(
        i=cand.i,
        j=cand.j,
        T_i_j=T,
        information=_information(result.information, verdict.overlap, T),
        confidence=float(result.confidence),
        overlap=verdict.overlap_fraction,
        residual=verdict.residual,
        refined=verdict.refined,
        method=verdict.method,
        accepted=not failed,
        reason="; ".join(failed),
        source=cand.source,
        seconds=seconds + time.perf_counter() - t0,
        estimate_translation=d_t,
        estimate_rotation=d_r,
    )


def _information(method_information: np.ndarray, overlap: OverlapResult | None, T_i_j: np.ndarray) -> np.ndarray:
    """(6, 6) information of ``T_i_j``: the method's when symmetric positive definite, else the overlap's
    point-to-point correspondences' (``correspondence_information``), else zeros."""
    if positive_definite(method_information):
        return 0.5 * (method_information + method_information.T)
    if overlap is not None and overlap.n_agree >= 3:
        info, _ = correspondence_information(overlap.points_i, overlap.points_j, T_i_j)
        if positive_definite(info):
            return 0.5 * (info + info.T)
    return np.zeros((6, 6))


def _estimate_disagreement(
    T_i_j: np.ndarray, pose_i: np.ndarray | None, pose_j: np.ndarray | None
) -> tuple[float, float]:
    """(metres, degrees) between ``T_i_j`` and the relative pose of the current estimate; NaN without it."""
    if pose_i is None or pose_j is None:
        return float("nan"), float("nan")
    delta = invert_pose(relative_pose(pose_i, pose_j)) @ T_i_j
    return float(np.linalg.norm(delta[:3, 3])), float(rotation_angle_deg(delta[:3, :3]))


def _pose_lookup(poses: np.ndarray | None, keyframe_ids: np.ndarray | list[int] | None) -> Callable[[int], Any]:
    """Frame index -> (4, 4) ``T_world_cam`` of the current estimate, or None where unknown."""
    if poses is None:
        return lambda _: None
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    ids = np.arange(len(poses)) if keyframe_ids is None else np.asarray(keyframe_ids, dtype=np.int64)
    if len(ids) != len(poses):
        raise ValueError(f"{len(poses)} poses for {len(ids)} keyframe ids")
    table = {int(f): k for k, f in enumerate(ids)}
    return lambda f: poses[table[f]] if f in table else None


def _log_summary(edges: list[LoopEdge]) -> None:
    kept = sum(e.accepted for e in edges)
    mean = np.mean([e.seconds for e in edges]) if edges else 0.0
    logger.info("loop verification: %d of %d candidates kept (%.3f s per candidate)", kept, len(edges), mean)
    for e in edges:
        if not e.accepted:
            logger.debug("loop %d-%d rejected: %s", e.i, e.j, e.reason)
