"""A pairwise method wrapped with Open3D refinement, the geometric check and a calibrated noise model.

``RefinedRegistration`` is what the register and loops stages register pairs with: the base method's pose, refined
(``recon.odometry.refine_pose``, ``register.refine``) and judged by the one geometric check (``recon.check``,
``register.check``); where that fails, a fallback pairwise method's pose (the register stage's cascade,
``register.fallback_method``), then a caller's motion guess, is refined and judged instead. Each estimate names the
method whose pose won. Every edge gets ``edge_information`` with the ``register.noise`` sigmas, so odometry and loop
edges share one noise model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from recon.check import GeometricCheck, OverlapResult, positive_definite
from recon.config import RegisterConfig
from recon.odometry import CloudCache, Refinement, refine_pose, runs_odometry, surface_fitness
from recon.pairwise.base import PairwiseMethod, PairwiseMethodBase, correspondence_information, register_many
from recon.types import Frame, PairResult

__all__ = ["EdgeEstimate", "RefinedRegistration", "edge_information"]


def edge_information(points_i: np.ndarray, points_j: np.ndarray, T_i_j: np.ndarray, sigma: float) -> np.ndarray:
    """(6, 6) information of ``T_i_j`` (rotation, translation; left perturbation) with translation sigma ``sigma``.

    points_i, points_j: (N, 3) agreeing depth points of the two cameras, metres. The mean point-to-point
    J^T J over the points (its translation block is the identity; its rotation block grows with the
    points' spread) divided by ``sigma^2`` (metres): the shape comes from the geometry, the scale from a
    calibrated per-edge noise, not from the point count (thousands of pixels are not independent
    measurements of a pose, and counting them as such would make every edge absurdly certain).
    """
    n = len(points_i)
    if n < 3:
        return np.zeros((6, 6))
    info, s = correspondence_information(points_i, points_j, T_i_j)
    mean = info * s**2 / n
    out = mean / sigma**2
    return 0.5 * (out + out.T)


@dataclass
class EdgeEstimate:
    """A registered, refined and checked pair: ``result`` (a ``PairResult``, ``T_a_b``) plus how it came about.

    refined: the odometry refinement was accepted. fallback: the base method failed and the pose came from
    refining the caller's initial guess. overlap: depth overlap (fraction of b's depth agreeing with a's)
    under the final pose, in [0, 1]; residual: median depth disagreement, metres (the geometric check's, so a
    caller such as loop verification never checks twice). base_confidence: the base method's. refine_fitness:
    the refinement's inlier fraction (NaN when not run). method: whose pose won (the base or fallback method's
    name, or ``motion guess``; '' when the pair failed). by_surface: the refinement's pose is ICP's, not the
    odometry's (``RefinedRegistration._by_surface``).
    """

    result: PairResult
    refined: bool = False
    fallback: bool = False
    overlap: float = 0.0
    residual: float = float("nan")
    base_confidence: float = 0.0
    refine_fitness: float = float("nan")
    refine_reason: str = ""
    method: str = ""
    by_surface: bool = False

    @property
    def success(self) -> bool:
        return self.result.success


class RefinedRegistration(PairwiseMethodBase):
    """A pairwise method wrapped with geometric refinement, a depth-agreement check and calibrated information.

    For each pair: the base method's ``T_a_b``; then, with ``config.refine.enabled``, Open3D refinement from it
    (``refine_pose``, with ICP's pose instead where it holds more of the surface: ``_by_surface``), kept when
    accepted; then the pose must pass the geometric check (``config.check``). The information matrix is
    ``edge_information`` of the agreeing points with sigma ``config.noise.translation`` (refined) or
    ``config.noise.translation_unrefined``, so every edge, odometry or loop, has the same noise model.
    The confidence is the odometry inlier fraction where refined, else the base method's.
    """

    name = "refined"

    def __init__(
        self,
        base: PairwiseMethod,
        config: RegisterConfig,
        fallback: PairwiseMethod | None = None,
        min_confidence: float = 0.0,
        by_surface: bool = False,
    ) -> None:
        self.base = base
        self.fallback = fallback
        """Registers a pair whose base pose fails (before the caller's guess is tried); None: no fallback."""
        self.min_confidence = min_confidence
        """An unrefined pose whose method's confidence is below this ranks under one that reaches it (the loops
        stage gives ``loops.min_confidence``, the gate its loops face after this)."""
        self.by_surface = by_surface and config.refine.surface_margin > 0
        """Methods' poses (not motion guesses) may take ICP's refinement (``_by_surface``): the register stage's
        keyframe pairs. Not loops: across hundreds of frames the two refinements pivot about the scene (ICP 0.5-1 deg
        off where the odometry is 2-4, its camera 4-12 cm off where the odometry's is 1-3; RedKitchen at full rate,
        22 of 101 loop candidates), and the trajectory's error grew."""
        self.config = config
        self.check = GeometricCheck(config.check)
        self.clouds = CloudCache()
        name = getattr(base, "name", "method")
        self.name = f"{name}+refine" if config.refine.enabled else name

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        return self.estimate_many([(frame_a, frame_b)])[0].result

    def register_many(self, pairs: list[tuple[Frame, Frame]]) -> list[PairResult]:
        return [e.result for e in self.estimate_many(pairs)]

    def estimate_many(
        self, pairs: list[tuple[Frame, Frame]], inits: list[np.ndarray | None] | None = None
    ) -> list[EdgeEstimate]:
        """One ``EdgeEstimate`` per (frame_a, frame_b); ``inits`` (optional, per pair) are guesses of ``T_a_b``
        refined when the base method fails (e.g. constant velocity for consecutive keyframes)."""
        bases = register_many(self.base, pairs) if pairs else []
        guesses = inits if inits is not None else [None] * len(pairs)
        return [self._finish(a, b, r, g) for (a, b), r, g in zip(pairs, bases, guesses, strict=True)]

    def _finish(self, frame_a: Frame, frame_b: Frame, base: PairResult, guess: np.ndarray | None) -> EdgeEstimate:
        """Refine and check the base method's pose; where that fails, the fallback method's, then ``guess``.

        A method's pose is refined within the tight ``refine.max_*`` bounds (it should already be close), or, with
        ``refine.wide``, by as much as the refinement goes when the pose after it passes the geometric check (else
        the unrefined pose is checked). Where the base pose is not both refined and passing, the fallback method's
        pose (when there is one) is tried the same way and wins when it ranks higher (``_Attempt.rank``: refined and
        passing, then passing at ``min_confidence``, then passing). Where that fails too and a guess
        is given, the guess is refined within the looser ``refine.guess_max_*`` bounds (a motion guess can be several
        centimetres off) and, when accepted and it passes the check, used instead (``fallback``).
        """
        start = time.perf_counter()
        cfg = self.config
        first = self._attempt(frame_a, frame_b, base.T_a_b if base.success else None, False)
        first.method, first.confidence = getattr(self.base, "name", "method"), float(base.confidence)
        best, second, again = first, None, None
        if self.fallback is not None and not (first.passed and first.refined):
            other = register_many(self.fallback, [(frame_a, frame_b)])[0]
            again = self._attempt(frame_a, frame_b, other.T_a_b if other.success else None, False)
            again.method, again.confidence = getattr(self.fallback, "name", "fallback"), float(other.confidence)
            if again.rank(self.min_confidence) > first.rank(self.min_confidence):
                best = again
        if guess is not None and cfg.refine.enabled and not (best.passed and best.refined):
            second = self._attempt(frame_a, frame_b, guess, True)
            second.method = "motion guess"
            if second.passed and second.refined:
                best = second
        extra = {
            "base_confidence": float(base.confidence),
            "refine_fitness": best.fitness,
            "refine_reason": best.refine_reason,
        }
        seconds = base.seconds + time.perf_counter() - start
        if best.T is None or not best.passed:
            reason = (base.reason or "registration failed") if best.T is None else best.check_reason
            if first.refine_reason and best.T is not None:
                reason += f"; {first.refine_reason}"
            if again is not None:
                reason += f"; {again.method}: {again.refine_reason or again.check_reason or 'registration failed'}"
            if second is not None:
                reason += f"; from the motion guess: {second.refine_reason or second.check_reason}"
            return EdgeEstimate(
                PairResult.failed(reason, seconds), overlap=best.overlap, residual=best.residual, **extra
            )
        return self._estimate(best, base.seconds, start, extra)

    def estimate_from_guess(self, frame_a: Frame, frame_b: Frame, guess: np.ndarray) -> EdgeEstimate | None:
        """The motion ``guess`` of ``T_a_b`` refined (within ``refine.guess_max_*``) and checked, without the base
        method: an estimate where the refinement is accepted and passes the check, else None (the caller then runs
        ``estimate_many``). For a camera whose motion is known to be smooth (frame-to-model tracking holding)."""
        start = time.perf_counter()
        if not self.config.refine.enabled:
            return None
        attempt = self._attempt(frame_a, frame_b, guess, True)
        if not (attempt.passed and attempt.refined):
            return None
        attempt.method = "motion guess"
        extra = {"base_confidence": 0.0, "refine_fitness": attempt.fitness, "refine_reason": attempt.refine_reason}
        return self._estimate(attempt, 0.0, start, extra)

    def _estimate(self, best: _Attempt, base_seconds: float, start: float, extra: dict[str, Any]) -> EdgeEstimate:
        """The estimate of a passing attempt: its pose with ``edge_information`` of the points that agree under it
        (failed where that information is degenerate)."""
        cfg = self.config
        T, ov = best.T, best.agreement
        assert T is not None and ov is not None
        sigma = cfg.noise.translation if best.refined else cfg.noise.translation_unrefined
        info = edge_information(ov.points_i, ov.points_j, T, sigma)
        seconds = base_seconds + time.perf_counter() - start
        if not positive_definite(info, tol=1e-9):
            return EdgeEstimate(
                PairResult.failed("degenerate geometry (information not positive definite)", seconds),
                overlap=ov.overlap,
                residual=ov.residual,
                **extra,
            )
        confidence = best.fitness if best.refined else best.confidence
        result = PairResult(
            T_a_b=T, success=True, confidence=float(np.clip(confidence, 0.0, 1.0)), information=info, seconds=seconds
        )
        return EdgeEstimate(
            result,
            best.refined,
            best.from_guess,
            ov.overlap,
            ov.residual,
            **extra,
            method=best.method,
            by_surface=best.by_surface,
        )

    def _attempt(self, frame_a: Frame, frame_b: Frame, start_pose: np.ndarray | None, from_guess: bool) -> _Attempt:
        """Refine ``start_pose`` (when refinement is on) and run the geometric check on the result."""
        cfg = self.config
        out = _Attempt(from_guess=from_guess)
        if start_pose is None:
            return out
        T = np.asarray(start_pose, dtype=np.float64)
        if cfg.refine.enabled:
            refine = cfg.refine
            wide = refine.wide and not from_guess
            bounds = (refine.guess_max_translation, refine.guess_max_rotation_deg) if from_guess else None
            limits = (np.inf, np.inf) if wide else bounds
            ref = refine_pose(frame_a, frame_b, T, refine, limits, self.clouds)
            if self.by_surface and not from_guess:
                ref, out.by_surface = self._by_surface(frame_a, frame_b, T, ref, limits)
            out.fitness, out.refine_reason = ref.fitness, ref.reason
            beyond_cap = ref.moved_m > refine.max_translation or ref.moved_deg > refine.max_rotation_deg
            if ref.accepted and wide and beyond_cap:
                if self._judge(out, frame_a, frame_b, ref.T_a_b):  # a wide move stands on the check alone
                    out.refined = True
                    return out
                out.refine_reason = (
                    f"refinement moved {ref.moved_m:.3f} m / {ref.moved_deg:.2f} deg and failed the check after it "
                    f"({out.check_reason})"
                )
            elif ref.accepted:
                T, out.refined = ref.T_a_b, True
            elif from_guess:
                return out  # an unrefined guess is no measurement
        self._judge(out, frame_a, frame_b, T)
        return out

    def _by_surface(
        self, frame_a: Frame, frame_b: Frame, start: np.ndarray, ref: Refinement, bounds: tuple[float, float] | None
    ) -> tuple[Refinement, bool]:
        """(the refinement to keep, whether it is ICP's): after an accepted odometry refinement ``ref``, ICP
        (``icp``) from the same ``start`` within the same ``bounds``; its pose wins where the share of frame b's
        surface that agrees under it (``surface_fitness``) gains ``refine.surface_margin`` more than the share of b's
        depth pixels that agree (the check's overlap) loses.

        The odometry weighs every pixel alike, so a person walking near the camera, a fifth of the pixels but little
        of the surface, can hold its minimum, and its pose follows them (SUN3D fragment 2 with walkers drawn in: 8-13
        cm off on pairs 2 frames apart, where ICP is 0.1-1.4 cm off); ICP's voxel clouds weigh the scene by area.
        Under ICP's pose such a mover's pixels disagree where it moved, a few percent of the view. The pixel term
        keeps an ICP stuck near a far start (its narrow basin) from winning: its surface share can rise by a few
        percent there too (depth near the ``depth_max`` cut and noisy far depth favour small moves), but most of the
        view's pixels lose their agreement (the synthetic room 9 cm from the identity: surface +0.05, pixels
        -0.06 to -0.10).
        """
        refine = self.config.refine
        if not ref.accepted or not runs_odometry(refine.method):
            return ref, False
        icp = refine_pose(frame_a, frame_b, start, replace(refine, method="icp"), bounds, self.clouds)
        ref = replace(ref, seconds=ref.seconds + icp.seconds)
        if not icp.accepted:
            return ref, False
        surface = icp.fitness - surface_fitness(frame_a, frame_b, ref.T_a_b, refine, self.clouds)
        pixels = self.check.overlap_gain(frame_a, frame_b, icp.T_a_b, ref.T_a_b)
        if surface + min(pixels, 0.0) < refine.surface_margin:
            return ref, False
        return replace(icp, seconds=ref.seconds), True

    def _judge(self, out: _Attempt, frame_a: Frame, frame_b: Frame, T: np.ndarray) -> bool:
        """Run the geometric check on ``T`` into ``out``; whether it passed."""
        out.T = T
        ov, out.check_reason = self.check(frame_a, frame_b, T)
        out.agreement, out.overlap, out.residual = ov, ov.overlap, ov.residual
        out.passed = not out.check_reason
        return out.passed


@dataclass
class _Attempt:
    """One pose hypothesis of ``RefinedRegistration._finish``: its refinement and geometric check."""

    from_guess: bool
    T: np.ndarray | None = None
    refined: bool = False
    fitness: float = float("nan")
    refine_reason: str = ""
    passed: bool = False
    check_reason: str = ""
    agreement: OverlapResult | None = None
    overlap: float = 0.0
    residual: float = float("nan")
    method: str = ""
    confidence: float = 0.0
    by_surface: bool = False

    def rank(self, min_confidence: float) -> int:
        """How good a hypothesis is, method-independently where possible: 3 refined and passing the check, 2 passing
        unrefined with the method's confidence at ``min_confidence``, 1 passing below it, 0 failing. Confidences of
        two methods are not on one scale, so they decide only against the gate a caller applies next: a loop's
        learned pose that passes the check at confidence 0.1 would be dropped there while a fallback's pose that
        passes at 0.7 is kept."""
        if not self.passed:
            return 0
        if self.refined:
            return 3
        return 2 if self.confidence >= min_confidence else 1
