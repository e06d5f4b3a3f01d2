"""pipelines/robustness/run.py's pure parts: the subsampling plan, the ATE ratios, the trust findings, the table.

Nothing here runs recon: rows are built by hand (a stressed set is written from a short real recording).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

MODULE = Path(__file__).resolve().parents[2] / "pipelines" / "robustness" / "run.py"


@pytest.fixture(scope="module")
def rb():
    spec = importlib.util.spec_from_file_location("robustness_run", MODULE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_plan_subsamples_real_sets_and_skips_short_ones(rb) -> None:
    plan = rb.plan_runs({"kitchen": 1000, "tum": 9, "synthetic": 120}, (5, 10, 20), {"kitchen", "tum"})
    got = [(p.dataset, p.step, p.frames, bool(p.skip)) for p in plan]
    assert got == [
        ("kitchen", 1, 1000, False),
        ("kitchen", 5, 200, False),
        ("kitchen", 10, 100, False),
        ("kitchen", 20, 50, False),
        ("tum", 1, 9, False),
        ("tum", 5, 2, True),
        ("tum", 10, 1, True),
        ("tum", 20, 1, True),
        ("synthetic", 1, 120, False),
    ]
    assert "leave 2" in plan[5].skip
    # 50 frames every 20th: frames 0, 20, 40 still run.
    assert not rb.plan_runs({"sun3d": 50}, (20,), {"sun3d"})[1].skip


def _row(rb, dataset, step, ate, trusted, status="ok"):
    return rb.Row(
        dataset, step, "default", [], 10, status=status, ate_cm=ate, trust={"trusted": trusted, "reasons": []}
    )


def test_ratios_and_trust_findings(rb) -> None:
    rows = [
        _row(rb, "sun3d", 1, 2.0, True),
        _row(rb, "sun3d", 5, 2.5, True),  # within 3x, silent: fine
        _row(rb, "sun3d", 10, 7.0, True),  # 3.5x, silent: missed
        _row(rb, "sun3d", 20, 30.0, False),  # 15x, flagged: caught
        _row(rb, "kitchen", 1, 3.0, False),  # full rate flagged: false alarm
        _row(rb, "kitchen", 5, 4.0, False),  # flagged within 3x
        _row(rb, "synthetic", 1, 0.2, True),
        _row(rb, "synthetic-moving", 1, 0.9, False),  # 4.5x the static room, flagged
        _row(rb, "tum", 5, None, None, status="skipped"),
        _row(rb, "sun3d-2", 20, None, None, status="failed"),
    ]
    rows[-1].trust = rows[-2].trust = {}
    rb.set_ratios(rows)
    assert rows[2].ate_ratio == pytest.approx(3.5) and rows[7].ate_ratio == pytest.approx(4.5)
    assert rows[7].baseline == "synthetic" and rows[-2].ate_ratio is None
    findings = rb.trust_findings(rows)
    assert findings["missed"] == ["sun3d step 10"]
    assert findings["caught"] == ["sun3d step 20", "synthetic-moving step 1"]
    assert findings["false_alarms"] == ["kitchen step 1"]
    assert findings["flagged_ok"] == ["kitchen step 5"]
    assert findings["silent_full_rate"] == ["sun3d step 1", "synthetic step 1"]
    assert findings["errored"] == ["sun3d-2 step 20"]
    text = rb.format_markdown(rows, {"command": "x", "variant": "default"})
    assert "| tum | 5 | 10 | skipped" in text and "NOT flagged: sun3d step 10" in text


def test_set_needs_a_variant_name(rb) -> None:
    with pytest.raises(SystemExit):
        rb.parse_args(["--out", "x", "--set", "train.steps=0"])
    args = rb.parse_args(["--out", "x", "--set", "train.steps=0", "--variant", "no-train", "--steps", "5,10"])
    assert args.variant == "no-train" and args.steps == (5, 10) and args.overrides == ["train.steps=0"]
    assert rb.parse_args(["--out", "x"]).variant == "default"


@pytest.mark.parametrize(
    "rolled", ["7scenes-redkitchen-rolled", "7scenes-redkitchen-blurred", "7scenes-redkitchen-walkers"]
)
def test_a_stressed_set_is_subsampled_and_measured_against_its_recording(rb, rolled) -> None:
    assert rolled in rb.DATASETS and rolled in rb.QUICK_SKIP
    plan = rb.plan_runs({rolled: 1000}, (5,), {*rb.REAL, *rb.STRESSED})
    assert [(p.step, p.frames) for p in plan] == [(1, 1000), (5, 200)]
    rows = [_row(rb, "7scenes-redkitchen", 1, 2.5, True), _row(rb, rolled, 1, 10.0, True)]
    rb.set_ratios(rows)
    assert rows[1].baseline == "7scenes-redkitchen" and rows[1].ate_ratio == pytest.approx(4.0)
    assert rb.trust_findings(rows)["missed"] == [f"{rolled} step 1"]


def test_a_written_set_is_kept_while_its_stamp_matches_and_rewritten_when_not(rb, tmp_path) -> None:
    folder, writes = tmp_path / "set", []

    def write() -> None:
        folder.mkdir()
        (folder / "frame").write_text(str(len(writes)))
        writes.append(1)

    assert rb._written(folder, "made.json", {"angle": 60}, write) == folder
    rb._written(folder, "made.json", {"angle": 60}, write)
    assert len(writes) == 1
    rb._written(folder, "made.json", {"angle": 30}, write)
    assert len(writes) == 2 and (folder / "frame").read_text() == "1"


def test_a_blurred_set_is_written_with_the_recordings_depth_and_poses_and_softer_colour(
    rb, shared_data, tmp_path
) -> None:
    import cv2
    import numpy as np

    from recon.io import open_sequence

    folder = rb._sequence_folder("tum-fr1-desk-9-blurred", shared_data, tmp_path)
    blurred, recorded = open_sequence(folder), open_sequence(shared_data / "tum-fr1-desk-9")
    assert len(blurred) == len(recorded)
    assert np.allclose(blurred.ground_truth.poses, recorded.ground_truth.poses, atol=1e-4)
    a, b = blurred[4], recorded[4]
    assert np.abs(a.depth - b.depth).max() < 1e-3

    def sharpness(color: np.ndarray) -> float:
        return float(cv2.Laplacian(cv2.cvtColor(color, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var())

    assert sharpness(a.color) < 0.7 * sharpness(b.color)


def test_a_walkers_set_is_written_with_someone_nearer_than_the_recorded_surface(rb, shared_data, tmp_path) -> None:
    import numpy as np

    from recon.io import open_sequence

    walked = open_sequence(rb._sequence_folder("tum-fr1-desk-9-walkers", shared_data, tmp_path))
    recorded = open_sequence(shared_data / "tum-fr1-desk-9")
    assert np.allclose(walked.ground_truth.poses, recorded.ground_truth.poses, atol=1e-4)
    # One walker for 9 frames, crossing the view at frame 4: there it stands nearer than the desk behind it.
    a, b = walked[4], recorded[4]
    changed = np.abs(a.depth - b.depth) > 1e-3
    assert changed.mean() > 0.01
    assert np.all(a.depth[changed & (b.depth > 0)] < b.depth[changed & (b.depth > 0)])
