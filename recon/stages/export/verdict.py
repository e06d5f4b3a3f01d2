"""Words before numbers: the report page's verdict and key figures, read from report.json's dict alone.

``verdict(report)`` says whether the reconstruction can be trusted and why, from what a run records: the share
of keyframe motion that was guessed (bridged) rather than measured, failed pairs, lost tracking (segments,
frames left out), the depth check's scale, and the ATE where there is ground truth; and, where the report has
one, from its ``trust`` section (``recon.stages.export.trust``), which then has the last word. ``key_figures(report)``
are the numbers a user reads first, with plain names and units. Both take the dict ``build_report`` makes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["LEVELS", "Verdict", "format_length", "key_figures", "verdict"]

LEVELS = ("good", "caution", "bad")
"""Verdict levels, best first."""

_HEADLINES = {"good": "Trustworthy", "caution": "Use with care", "bad": "Not trustworthy"}

BRIDGED_CAUTION, BRIDGED_BAD = 0.05, 0.2
"""Shares of the consecutive keyframe links whose motion was guessed (bridged)."""
SCALE_CAUTION, SCALE_BAD = 0.03, 0.1
"""|depth-check scale - 1|: how far the trajectory's translations disagree with the depth."""
ATE_CAUTION_M, ATE_BAD_M = 0.05, 0.15
"""ATE RMSE against ground truth, metres."""
COVERAGE_CAUTION, COVERAGE_BAD = 0.95, 0.5
"""Share of the frames in the reconstructed segment."""


@dataclass
class Verdict:
    """``level`` (one of ``LEVELS``), a ``headline`` ("Trustworthy", ...), the ``problems`` that set the level
    (sentences, worst first) and the ``checks`` that passed (sentences)."""

    level: str
    headline: str
    problems: list[str] = field(default_factory=list)
    checks: list[str] = field(default_factory=list)


def verdict(report: Mapping[str, Any]) -> Verdict:
    """Whether the run's result can be trusted, and why (see the module docstring).

    Where the report has a ``trust`` section (``recon.stages.export.trust.assess_trust``) it decides trusted or
    not, with its reasons first; the checks here then only add cautions (never "Not trustworthy") for what it
    passed.
    """
    found: list[tuple[str, str, bool]] = []  # (level, sentence, whether a trust section judges it too)
    checks: list[str] = []
    for judge in (_judge_coverage, _judge_bridges, _judge_failed_pairs, _judge_scale, _judge_ate):
        level, sentence = judge(report)
        if sentence:
            overlaps = judge in (_judge_coverage, _judge_bridges, _judge_scale)
            (checks.append(sentence) if level == "good" else found.append((level, sentence, overlaps)))
    found.sort(key=lambda item: -LEVELS.index(item[0]))
    trust = report.get("trust")
    if isinstance(trust, Mapping) and "trusted" in trust:
        if not trust["trusted"]:
            reasons = [str(r) for r in trust.get("reasons", [])] or ["the run's own checks failed"]
            return Verdict("bad", _HEADLINES["bad"], reasons + [s for _, s, overlaps in found if not overlaps], checks)
        found = [("caution", sentence, overlaps) for _, sentence, overlaps in found]
    level = found[0][0] if found else "good"
    return Verdict(level, _HEADLINES[level], [s for _, s, _ in found], checks)


def _judge_coverage(report: Mapping[str, Any]) -> tuple[str, str]:
    s = report.get("summary", {})
    frames, kept, segments = s.get("frames", 0), s.get("frames_reconstructed", 0), s.get("segments", 1)
    if not frames:
        return "good", ""
    share = kept / frames
    if segments <= 1 and share >= COVERAGE_CAUTION:
        return "good", f"tracking held: {kept} of {frames} frames are in the reconstruction"
    level = "bad" if share < COVERAGE_BAD else "caution"
    lost = f"tracking was lost, leaving {segments} separate pieces; " if segments > 1 else ""
    return level, f"{lost}only {kept} of {frames} frames ({share:.0%}) are in the reconstruction"


def _judge_bridges(report: Mapping[str, Any]) -> tuple[str, str]:
    s = report.get("summary", {})
    bridged, consecutive = s.get("edges_bridge", 0), s.get("edges_odometry", 0) + s.get("edges_bridge", 0)
    if not consecutive:
        return "good", ""
    share = bridged / consecutive
    if share <= BRIDGED_CAUTION:
        if bridged == 0:
            return "good", "every keyframe-to-keyframe motion was measured (none guessed)"
        return "good", f"only {bridged} of {consecutive} keyframe-to-keyframe motions were guessed (bridged)"
    level = "bad" if share > BRIDGED_BAD else "caution"
    return level, (
        f"{bridged} of {consecutive} keyframe-to-keyframe motions ({share:.0%}) could not be measured and were "
        "guessed from the previous motion (bridged)"
    )


def _judge_failed_pairs(report: Mapping[str, Any]) -> tuple[str, str]:
    failed = sum(int(row.get("failed", 0)) for row in report.get("edges", {}).values())
    unreadable = sum(1 for f in report.get("failures", []) if isinstance(f, Mapping) and f.get("kind") == "unreadable")
    if not failed and not unreadable:
        return "good", ""
    parts = [f"{failed} frame pairs failed to register"] if failed else []
    parts += [f"{unreadable} frames could not be read"] if unreadable else []
    return "caution", " and ".join(parts)


def _judge_scale(report: Mapping[str, Any]) -> tuple[str, str]:
    scale = report.get("depth_check", {}).get("estimate_scale")
    if scale is None or not math.isfinite(scale):
        return "good", ""
    off = abs(scale - 1.0)
    if off <= SCALE_CAUTION:
        return "good", f"the depth agrees with the trajectory's scale ({scale:.3f}; 1 is exact)"
    level = "bad" if off > SCALE_BAD else "caution"
    # Translations scaled by s agree best with the depth, so the trajectory's moves are 1 / s of the depth's.
    direction = "short" if scale > 1.0 else "long"
    return level, (
        f"the depth says the trajectory's moves are {abs(1.0 / scale - 1.0):.0%} too {direction} "
        f"(depth-check scale {scale:.3f}; 1 is exact)"
    )


def _judge_ate(report: Mapping[str, Any]) -> tuple[str, str]:
    ate = report.get("metrics", {}).get("ate", {})
    rmse = ate.get("rmse_m")
    if rmse is None or not math.isfinite(rmse):
        return "good", ""
    text = f"the trajectory is within {format_length(rmse)} (RMSE) of the ground truth"
    if rmse <= ATE_CAUTION_M:
        return "good", text
    return ("bad" if rmse > ATE_BAD_M else "caution"), text.replace("is within", "is off by")


def format_length(metres: float | None) -> str:
    """A length with a unit that suits it: mm below 1 cm, cm below 1 m, else m; 'n/a' when unknown."""
    if metres is None or not math.isfinite(metres):
        return "n/a"
    if abs(metres) < 0.01:
        return f"{metres * 1000:.2f} mm"
    if abs(metres) < 1.0:
        return f"{metres * 100:.2f} cm"
    return f"{metres:.3f} m"


def key_figures(report: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(plain name, value with units) rows of the numbers a user reads first."""
    s = report.get("summary", {})
    rows: list[tuple[str, str]] = []
    frames, kept = s.get("frames", 0), s.get("frames_reconstructed", 0)
    if frames:
        rows.append(("Frames in the reconstruction", f"{kept:,} of {frames:,} ({kept / frames:.0%})"))
    rows.append(("Keyframes", f"{s.get('keyframes', 0):,}"))
    rows += _accuracy_rows(report)
    rows.append(
        (
            "Keyframe links",
            f"{s.get('edges_odometry', 0)} to the next keyframe, {s.get('edges_skip', 0)} to the one after; "
            f"{s.get('edges_refined', 0)} refined, {s.get('edges_bridge', 0)} guessed (bridged)",
        )
    )
    failed = sum(int(row.get("failed", 0)) for row in report.get("edges", {}).values())
    rows.append(("Frame pairs that failed to register", f"{failed}"))
    rows.append(
        (
            "Loop closures",
            f"{s.get('loops_kept', 0)} kept, {s.get('loops_rejected', 0)} rejected "
            f"of {s.get('loop_candidates', 0)} candidates",
        )
    )
    rows.append(("Tracking segments", f"{s.get('segments', 1)}"))
    rows.append(("Mesh", f"{s.get('mesh_vertices', 0):,} vertices, {s.get('mesh_triangles', 0):,} triangles"))
    rows.append(("Processing time", _time_text(report.get("timings", {}), s.get("frames_per_second"))))
    rows.append(("Pairwise method", str(s.get("method", "n/a"))))
    return rows


def _accuracy_rows(report: Mapping[str, Any]) -> list[tuple[str, str]]:
    rows = []
    metrics = report.get("metrics", {})
    ate, rpe = metrics.get("ate"), metrics.get("rpe")
    if ate:
        rows.append(
            (
                "Trajectory error against ground truth (ATE)",
                f"{format_length(ate.get('rmse_m'))} RMSE, {format_length(ate.get('max_m'))} at worst, "
                f"over {ate.get('matched', 0)} poses",
            )
        )
    if rpe:
        step = rpe.get("delta_frames", 1)
        rows.append(
            (
                f"Drift per {step} frame{'s' if step != 1 else ''} (RPE)",
                f"{format_length(rpe.get('trans_rmse_m'))} and {rpe.get('rot_rmse_deg', float('nan')):.3f}° RMSE",
            )
        )
    check = report.get("depth_check", {})
    if "estimate_scale" in check:
        truth = check.get("ground_truth_scale")
        text = f"{check['estimate_scale']:.3f} (1: the trajectory's moves agree with the depth)"
        rows.append(("Scale check against the depth", text + (f"; ground truth {truth:.3f}" if truth else "")))
    return rows


def _time_text(timings: Mapping[str, float], fps: float | None) -> str:
    total = sum(timings.values())
    train = timings.get("train")
    text = f"{total:.1f} s" + (f" (training {train:.1f} s)" if train else "")
    return text + (f"; {fps:.1f} frames/s without training" if fps else "")
