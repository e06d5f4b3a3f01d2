"""The report page's words: the verdict and the key figures, from report.json's dict alone."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from recon.stages.export.verdict import format_length, key_figures, verdict

GOOD: dict[str, Any] = {
    "summary": {
        "sequence": "room",
        "frames": 200,
        "frames_reconstructed": 200,
        "keyframes": 40,
        "segments": 1,
        "edges_odometry": 39,
        "edges_skip": 38,
        "edges_bridge": 0,
        "edges_refined": 77,
        "loop_candidates": 6,
        "loops_kept": 4,
        "loops_rejected": 2,
        "mesh_vertices": 123456,
        "mesh_triangles": 234567,
        "frames_per_second": 5.0,
        "method": "learned+refine",
    },
    "timings": {"train": 30.0, "register": 20.0, "fuse": 10.0},
    "metrics": {"ate": {"rmse_m": 0.012, "max_m": 0.04, "matched": 200}, "rpe": {"delta_frames": 1}},
    "depth_check": {"gap_frames": 5, "estimate_scale": 1.01, "ground_truth_scale": 1.0},
    "edges": {"odometry": {"count": 39, "failed": 0}, "skip": {"count": 38, "failed": 0}},
    "failures": [],
}


def changed(**sections: dict[str, Any]) -> dict[str, Any]:
    report = copy.deepcopy(GOOD)
    for name, values in sections.items():
        report.setdefault(name, {}).update(values)
    return report


def test_a_good_run_is_trustworthy_and_says_why() -> None:
    v = verdict(GOOD)
    assert (v.level, v.headline, v.problems) == ("good", "Trustworthy", [])
    text = " ".join(v.checks)
    assert "200 of 200 frames" in text and "none guessed" in text and "1.010" in text and "1.20 cm" in text


@pytest.mark.parametrize(
    ("sections", "level", "words"),
    [
        ({"summary": {"edges_bridge": 3, "edges_odometry": 36}}, "caution", "3 of 39"),
        ({"summary": {"edges_bridge": 12, "edges_odometry": 27}}, "bad", "guessed"),
        ({"summary": {"segments": 3, "frames_reconstructed": 150}}, "caution", "3 separate pieces"),
        ({"summary": {"frames_reconstructed": 60}}, "bad", "only 60 of 200"),
        ({"depth_check": {"estimate_scale": 1.06}}, "caution", "too short"),
        ({"depth_check": {"estimate_scale": 0.8}}, "bad", "25% too long"),
        ({"metrics": {"ate": {"rmse_m": 0.08}}}, "caution", "off by 8.00 cm"),
        ({"metrics": {"ate": {"rmse_m": 0.5}}}, "bad", "off by 50.00 cm"),
        ({"edges": {"odometry": {"count": 37, "failed": 2}}}, "caution", "2 frame pairs failed"),
    ],
)
def test_each_problem_sets_the_level_with_a_plain_reason(sections: dict, level: str, words: str) -> None:
    v = verdict(changed(**sections))
    assert v.level == level and any(words in p for p in v.problems), v


def test_without_ground_truth_or_depth_check_the_other_checks_decide() -> None:
    report = changed()
    del report["metrics"], report["depth_check"]
    assert verdict(report).level == "good"


def test_a_trust_section_has_the_last_word() -> None:
    distrusted = changed(trust={"trusted": False, "reasons": ["only 70% of consecutive keyframe pairs passed"]})
    distrusted["metrics"]["ate"]["rmse_m"] = 0.08
    v = verdict(distrusted)
    assert v.level == "bad" and v.problems[0].startswith("only 70%") and any("8.00 cm" in p for p in v.problems)
    # Trusted by it: the checks here can still advise care, but not distrust.
    v = verdict(changed(trust={"trusted": True, "reasons": []}, depth_check={"estimate_scale": 0.8}))
    assert v.level == "caution" and v.headline == "Use with care"


def test_key_figures_have_plain_names_and_units() -> None:
    rows = dict(key_figures(GOOD))
    assert rows["Frames in the reconstruction"] == "200 of 200 (100%)"
    assert rows["Trajectory error against ground truth (ATE)"].startswith("1.20 cm RMSE, 4.00 cm at worst")
    assert rows["Loop closures"] == "4 kept, 2 rejected of 6 candidates"
    assert rows["Mesh"] == "123,456 vertices, 234,567 triangles"
    assert rows["Processing time"].startswith("60.0 s (training 30.0 s)")
    assert not any("_" in name for name in rows)  # no raw keys such as edges_skip


def test_format_length_picks_a_unit() -> None:
    assert [format_length(x) for x in (0.00063, 0.0123, 2.5, None, float("nan"))] == [
        "0.63 mm",
        "1.23 cm",
        "2.500 m",
        "n/a",
        "n/a",
    ]
