"""Result markers (when a sequence counts as complete) and the summary files."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from recon.batch.summary import MARKER_NAME, REPORT_NAME, BatchSummary, SequenceResult, read_result, write_summaries


def test_read_result_needs_report_and_matching_marker(tmp_path: Path) -> None:
    assert read_result(tmp_path) is None
    (tmp_path / MARKER_NAME).write_text(json.dumps({"status": "ok", "fingerprint": "abc"}))
    assert read_result(tmp_path) is None  # no report.json
    (tmp_path / REPORT_NAME).write_text('{"frames": 3')
    assert read_result(tmp_path) is None  # report.json does not parse
    (tmp_path / REPORT_NAME).write_text('{"frames": 3}')
    assert read_result(tmp_path, "abc") is not None
    assert read_result(tmp_path, "other config") is None


def test_summary_files(tmp_path: Path) -> None:
    rows = [
        SequenceResult("a", "ok", "/data/a", frames=20, wall_s=3.5, ate_rmse_m=0.012, attempts=1),
        SequenceResult("b", "failed", "/data/b", wall_s=0.4, error="InputError: /data/b/rgb.txt: bad | x", attempts=2),
        SequenceResult("c", "ok", "/data/c", frames=10, wall_s=2.0, cached=True),
    ]
    paths = write_summaries(BatchSummary(tmp_path, rows, wall_s=5.0, engine="local"))
    data = json.loads(paths["json"].read_text())
    assert [r["name"] for r in data["sequences"]] == ["a", "b", "c"]
    assert data["sequences"][1]["error"].startswith("InputError") and data["sequences"][0]["error"] is None
    assert data["sequences"][2]["ate_rmse_m"] is None
    assert data["totals"] == {
        "sequences": 3,
        "ok": 2,
        "failed": 1,
        "cached": 1,
        "frames": 30,
        "work_s": 3.9,
        "wall_s": 5.0,
        "ate_rmse_m_mean": 0.012,
        "engine": "local",
    }
    table = list(csv.DictReader(paths["csv"].open()))
    assert [r["status"] for r in table] == ["ok", "failed", "ok"] and table[1]["frames"] == ""
    md = paths["md"].read_text()
    assert "bad \\| x" in md and "| failed | 1 |" in md
