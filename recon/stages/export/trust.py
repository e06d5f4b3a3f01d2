"""Whether a run can be trusted, from what it measured about itself (no ground truth needed).

A reconstruction whose registration failed quietly still produces a mesh and a trajectory; these signals say so:

- redundancy: a reconstruction of one keyframe pair has nothing to check it against (no skip edge, no loop);
- bridged share: consecutive keyframe pairs that no method registered, stood in for by constant velocity;
- check pass rate: consecutive keyframe pairs whose pose passed the geometric check;
- segments: tracking lost for good at least once (only the largest segment is reconstructed);
- frames reconstructed: the share of the recording in that segment;
- depth scale: the scale of the trajectory's translations that the frames' own depth agrees with (about 1 for a
  metric trajectory; ``recon.evaluate.trajectory_depth_scale``);
- moving depth: the share of the frames' depth that other registered frames see through (``recon.dynamic``):
  people walking through much of the view, whom pairwise registration may follow (or poses that disagree).

The limits are wide enough that every full-rate shared sequence passes (bridged 0, pass rate 1, one segment,
depth scale 0.96-1.11 on the benchmark's sets) and tight enough that the failures seen on keyframe-only and crowded
recordings (a third or a sixth of their keyframe pairs bridged) are flagged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["TrustLimits", "assess_trust"]


@dataclass(frozen=True)
class TrustLimits:
    """Where each signal stops being trustworthy."""

    min_keyframe_pairs: int = 2
    """Fewer consecutive keyframe pairs than this leave no measurement to cross-check another (a 5-frame clip)."""
    max_bridged_share: float = 0.1
    min_check_pass_rate: float = 0.85
    max_segments: int = 1
    min_frames_reconstructed: float = 0.9
    max_depth_scale_error: float = 0.2
    """|depth scale - 1| beyond this flags a trajectory too long or too short for its depth."""
    max_moving_depth_share: float = 0.15
    """More moving depth than this flags the run: the shared recordings show 0.00-0.08 at full rate and up to 0.12
    subsampled; a walker through a SUN3D clip 0.15-0.41, with the poses 3-21 cm off."""


def assess_trust(report: dict[str, Any], limits: TrustLimits | None = None) -> dict[str, Any]:
    """report.json's ``trust`` section from the rest of the report (``recon.stages.export.report.build_report``).

    Returns ``trusted`` (bool), ``reasons`` (one plain sentence per failed signal, empty when trusted) and the
    signals themselves: ``bridged_share``, ``check_pass_rate``, ``segments``, ``frames_reconstructed``,
    ``depth_scale``, ``moving_depth_share`` (None where not measured).
    """
    limits = limits if limits is not None else TrustLimits()
    summary = report.get("summary", {})
    odometry = report.get("edges", {}).get("odometry", {})
    attempted = int(odometry.get("count", 0)) + int(odometry.get("failed", 0))
    pairs = max(int(summary.get("keyframes", 0)) - int(summary.get("segments", 1)), 0)
    bridged = int(summary.get("edges_bridge", 0))
    frames = int(summary.get("frames", 0))
    depth = report.get("depth_check", {})
    signals = {
        "keyframe_pairs": pairs,
        "bridged_share": bridged / pairs if pairs else 0.0,
        "check_pass_rate": int(odometry.get("count", 0)) / attempted if attempted else None,
        "segments": int(summary.get("segments", 1)),
        "frames_reconstructed": int(summary.get("frames_reconstructed", 0)) / frames if frames else None,
        "depth_scale": depth.get("estimate_scale"),
        "moving_depth_share": summary.get("moving_depth_share"),
    }
    reasons = _reasons(signals, bridged, pairs, limits)
    return {"trusted": not reasons, "reasons": reasons, **signals}


def _reasons(signals: dict[str, Any], bridged: int, pairs: int, limits: TrustLimits) -> list[str]:
    out = []
    if 0 < pairs < limits.min_keyframe_pairs:
        out.append(f"only {pairs} keyframe pair: nothing cross-checks its registration")
    if signals["bridged_share"] > limits.max_bridged_share:
        out.append(f"{bridged} of {pairs} consecutive keyframe pairs could not be registered (bridged by a guess)")
    rate = signals["check_pass_rate"]
    if rate is not None and rate < limits.min_check_pass_rate:
        out.append(f"only {rate:.0%} of consecutive keyframe pairs passed the geometric check")
    if signals["segments"] > limits.max_segments:
        out.append(f"tracking was lost: {signals['segments']} segments, only the largest is reconstructed")
    covered = signals["frames_reconstructed"]
    if covered is not None and covered < limits.min_frames_reconstructed:
        out.append(f"only {covered:.0%} of the frames are in the reconstruction")
    scale = signals["depth_scale"]
    if scale is not None and abs(scale - 1.0) > limits.max_depth_scale_error:
        out.append(f"the frames' depth says the trajectory is {scale:.2f}x its true size")
    moving = signals["moving_depth_share"]
    if moving is not None and moving > limits.max_moving_depth_share:
        out.append(f"{moving:.0%} of the depth moved between frames: the poses may have followed something moving")
    return out
