"""Pairwise benchmark: register frame pairs a fixed gap apart and score them against ground truth.

The paper's protocol (Sec. 5): pairs 20 frames apart; rotation, translation and chamfer errors,
reported as accuracy at thresholds plus mean and median. The metrics themselves live in
``recon.evaluate``; this module picks the pairs, runs a method, and collects records and a summary.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from recon.errors import ReconError
from recon.evaluate import (
    chamfer_error_cm,
    format_table,
    pairwise_summary,
    rotation_error_deg,
    translation_error_cm,
)
from recon.framecache import FrameCache
from recon.geometry import backproject, relative_pose
from recon.model.augment import roll_frame
from recon.pairwise.base import PairwiseMethod, register_many
from recon.types import Frame, PairResult, Sequence

log = logging.getLogger(__name__)

__all__ = ["PairRecord", "PairsEvaluation", "evaluate_pairs", "format_summary_table", "gt_pairs", "pair_roll_deg"]

CHAMFER_STRIDE = 4
CHAMFER_MAX_POINTS = 20_000
"""The chamfer error is computed on frame b's valid points every ``CHAMFER_STRIDE`` pixels, all of them up to
``CHAMFER_MAX_POINTS`` (640x480 gives at most 19,200: about the density of the paper's 128x128 clouds).
The value depends on density (sparser clouds read higher): on SUN3D sift-refit pairs, 4,096 random points
gave 2.6 cm where these 17k gave 2.35 cm and all 270k pixels 1.5 cm."""


@dataclass
class PairRecord:
    """One scored pair: frames i (a) and j (b) of the sequence, errors of the predicted ``T_a_b``.

    Errors of a failed pair are those of the identity pose (what the method returned). chamfer_cm is
    computed on frame b's valid-depth points (nan if it has none). ms: the method's own time for the
    pair, milliseconds.
    """

    i: int
    j: int
    rot_err_deg: float
    trans_err_cm: float
    chamfer_cm: float
    failed: bool
    reason: str
    ms: float


@dataclass
class PairsEvaluation:
    """All records of one method on one sequence, and their summary.

    summary: flat keys ``pairs``, ``failed``, ``rot_acc_{5,10,45}``, ``rot_mean``, ``rot_median``,
    ``trans_acc_{5,10,25}``, ``trans_mean``, ``trans_median``, ``chamfer_acc_{1,5,10}``,
    ``chamfer_mean``, ``chamfer_median`` (percent, degrees, cm; a failed pair is wrong in every
    accuracy) and ``ms_median`` (milliseconds per pair).
    """

    method: str
    sequence: str
    gap: int
    records: list[PairRecord] = field(default_factory=list)
    summary: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dictionary."""
        return {
            "method": self.method,
            "sequence": self.sequence,
            "gap": self.gap,
            "summary": dict(self.summary),
            "records": [asdict(r) for r in self.records],
        }


def gt_pairs(sequence: Sequence, gap: int = 20, stride: int = 1, max_pairs: int | None = None) -> list[tuple[int, int]]:
    """Frame index pairs (i, i + gap), i = 0, stride, ... < len - gap, where both frames have ground truth.

    Raises ReconError when the sequence has no ground truth or no such pair.
    """
    if gap < 1 or stride < 1:
        raise ReconError(f"gap and stride must be >= 1 (got gap {gap}, stride {stride})")
    if not sequence.has_ground_truth:
        raise ReconError(f"sequence {sequence.name!r} has no ground-truth poses to evaluate pairs against")
    if len(sequence) <= gap:
        raise ReconError(f"sequence {sequence.name!r} has {len(sequence)} frames: too short for pairs {gap} apart")
    with_gt = {int(k) for k in np.asarray(sequence.ground_truth_index)}
    pairs = [(i, i + gap) for i in range(0, len(sequence) - gap, stride) if i in with_gt and i + gap in with_gt]
    if not pairs:
        raise ReconError(f"sequence {sequence.name!r} has no pair {gap} frames apart with ground truth on both")
    return pairs[:max_pairs] if max_pairs is not None else pairs


def evaluate_pairs(
    sequence: Sequence,
    method: PairwiseMethod,
    gap: int = 20,
    stride: int = 1,
    max_pairs: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    batch_size: int = 1,
    roll_deg: float = 0.0,
    seed: int = 0,
) -> PairsEvaluation:
    """Register every pair of ``gt_pairs(sequence, gap, stride, max_pairs)`` with ``method`` and score it.

    Ground truth ``T_a_b = inv(T_world_a) @ T_world_b`` with a = frame i, b = frame j. Pairs go to the
    method ``batch_size`` at a time through ``register_many``. progress(done, total) is called after
    each batch. roll_deg > 0: frame b of each pair is rolled about its principal point by an angle drawn
    uniformly from [-roll_deg, roll_deg] (``recon.model.augment.roll_frame``; the same angle for every method,
    from ``seed`` and the pair), its ground truth composed with the roll. Raises ReconError when the sequence
    has no ground truth or is shorter than ``gap``.
    """
    pairs = gt_pairs(sequence, gap, stride, max_pairs)
    # Pairs advance in i, so the frames from i to i + gap of a batch are all that is needed at once.
    frames = FrameCache(sequence, capacity=gap // max(stride, 1) + 2 * max(batch_size, 1) + 2)
    records: list[PairRecord] = []
    for start in range(0, len(pairs), max(batch_size, 1)):
        chunk = pairs[start : start + max(batch_size, 1)]
        loaded = [(frames.require(i), _rolled(frames.require(j), roll_deg, seed, i, j)) for i, j in chunk]
        results = register_many(method, loaded)
        for (i, j), (frame_a, frame_b), result in zip(chunk, loaded, results, strict=True):
            records.append(_score(i, j, frame_a, frame_b, result))
        if progress is not None:
            progress(len(records), len(pairs))
    name = getattr(method, "name", type(method).__name__)
    failed = [r for r in records if r.failed]
    if failed:
        log.info("%s: %d of %d pairs failed (first: %s)", name, len(failed), len(records), failed[0].reason)
    return PairsEvaluation(method=name, sequence=sequence.name, gap=gap, records=records, summary=summarize(records))


def pair_roll_deg(roll_deg: float, seed: int, i: int, j: int) -> float:
    """The in-plane roll of pair (i, j)'s frame b in a rolled evaluation: uniform in [-roll_deg, roll_deg]."""
    return float(np.random.default_rng([seed, i, j]).uniform(-roll_deg, roll_deg))


def _rolled(frame_b: Frame, roll_deg: float, seed: int, i: int, j: int) -> Frame:
    return roll_frame(frame_b, pair_roll_deg(roll_deg, seed, i, j)) if roll_deg > 0 else frame_b


def summarize(records: list[PairRecord]) -> dict[str, float]:
    """The flat summary of ``PairsEvaluation`` from its records."""
    summary = dict(
        pairwise_summary(
            np.array([r.rot_err_deg for r in records]),
            np.array([r.trans_err_cm for r in records]),
            np.array([r.chamfer_cm for r in records]),
            np.array([r.failed for r in records], dtype=bool),
        )
    )
    summary["ms_median"] = float(np.median([r.ms for r in records])) if records else float("nan")
    return summary


def _score(i: int, j: int, frame_a: Frame, frame_b: Frame, result: PairResult) -> PairRecord:
    """Errors of ``result.T_a_b`` against the ground truth (the identity's where the pair failed)."""
    T_gt = relative_pose(frame_a.T_world_cam, frame_b.T_world_cam)
    T_pred = result.T_a_b if result.success else np.eye(4)
    points_b, _ = backproject(frame_b.depth, frame_b.intrinsics, CHAMFER_STRIDE)
    chamfer = chamfer_error_cm(points_b, T_pred, T_gt, max_points=CHAMFER_MAX_POINTS) if len(points_b) else np.nan
    return PairRecord(
        i=i,
        j=j,
        rot_err_deg=float(rotation_error_deg(T_pred[:3, :3], T_gt[:3, :3])),
        trans_err_cm=float(translation_error_cm(T_pred[:3, 3], T_gt[:3, 3])),
        chamfer_cm=float(chamfer),
        failed=not result.success,
        reason=result.reason,
        ms=1000.0 * float(result.seconds),
    )


# ----------------------------------------------------------------------------------------------- tables

_COLUMNS: list[tuple[str, str, str]] = [
    ("pairs", "pairs", "{:.0f}"),
    ("failed", "failed", "{:.0f}"),
    ("rot_acc_5", "R 5°", "{:.1f}"),
    ("rot_acc_10", "R 10°", "{:.1f}"),
    ("rot_acc_45", "R 45°", "{:.1f}"),
    ("rot_mean", "R mean", "{:.2f}"),
    ("rot_median", "R med", "{:.2f}"),
    ("trans_acc_5", "t 5cm", "{:.1f}"),
    ("trans_acc_10", "t 10cm", "{:.1f}"),
    ("trans_acc_25", "t 25cm", "{:.1f}"),
    ("trans_mean", "t mean", "{:.2f}"),
    ("trans_median", "t med", "{:.2f}"),
    ("chamfer_acc_1", "C 1cm", "{:.1f}"),
    ("chamfer_acc_5", "C 5cm", "{:.1f}"),
    ("chamfer_acc_10", "C 10cm", "{:.1f}"),
    ("chamfer_mean", "C mean", "{:.2f}"),
    ("chamfer_median", "C med", "{:.2f}"),
    ("ms_median", "ms/pair", "{:.0f}"),
]


def format_summary_table(rows: dict[str, dict[str, float]]) -> str:
    """Markdown table, one row per method (name -> ``PairsEvaluation.summary``), the paper's columns.

    Accuracies in percent, rotation in degrees, translation and chamfer in cm, time in median ms per
    pair. A key missing from a summary shows as an empty cell, a non-finite value as ``-``.
    """
    table = {
        name: {title: _cell(summary[key], fmt) for key, title, fmt in _COLUMNS if key in summary}
        for name, summary in rows.items()
    }
    if not table:
        return format_table({"": {title: "" for _, title, _ in _COLUMNS}}, label="method")
    return format_table(table, label="method")


def _cell(value: float, fmt: str) -> str:
    value = float(value)
    return fmt.format(value) if np.isfinite(value) else "-"
