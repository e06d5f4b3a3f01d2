"""The trust section: silent on a run that measured itself well, one plain reason per failed signal otherwise."""

from __future__ import annotations

from typing import Any

import pytest

from recon.stages.export.trust import assess_trust


def _report(keyframes: int = 25, bridges: int = 0, failed: int = 0, segments: int = 1, **extra: Any) -> dict:
    registered = keyframes - segments - bridges
    summary = {"frames": 120, "frames_reconstructed": extra.pop("reconstructed", 120), "keyframes": keyframes}
    summary |= {"segments": segments, "edges_bridge": bridges, "moving_depth_share": extra.pop("moving", 0.03)}
    return {
        "summary": summary,
        "edges": {"odometry": {"count": registered, "failed": failed}},
        "depth_check": {"estimate_scale": extra.pop("scale", 1.0)},
    }


def test_a_good_run_is_trusted() -> None:
    trust = assess_trust(_report())
    assert trust["trusted"] and trust["reasons"] == []
    assert trust["keyframe_pairs"] == 24 and trust["bridged_share"] == 0.0
    assert trust["check_pass_rate"] == 1.0 and trust["depth_scale"] == 1.0
    assert assess_trust(_report(moving=0.12))["trusted"]  # the most a shared recording shows, subsampled


@pytest.mark.parametrize(
    ("report", "words"),
    [
        (_report(keyframes=13, bridges=4, failed=4), "4 of 12 consecutive keyframe pairs"),  # keyframe-only capture
        (_report(keyframes=25, failed=6), "passed the geometric check"),
        (_report(segments=2), "tracking was lost"),
        (_report(reconstructed=60), "50% of the frames"),
        (_report(scale=1.4), "1.40x its true size"),
        (_report(keyframes=2), "nothing cross-checks"),  # five frames of a keyframe-only recording
        (_report(moving=0.36), "36% of the depth moved"),  # someone walking through a SUN3D clip, poses 14 cm off
    ],
)
def test_each_failed_signal_is_named(report: dict, words: str) -> None:
    trust = assess_trust(report)
    assert not trust["trusted"]
    assert any(words in reason for reason in trust["reasons"]), trust["reasons"]


def test_a_short_clip_without_pairs_or_depth_check_is_not_flagged() -> None:
    report = {"summary": {"frames": 2, "frames_reconstructed": 2, "keyframes": 1, "segments": 1}}
    assert assess_trust(report)["trusted"]
