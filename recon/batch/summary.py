"""What a batch leaves on disk: each sequence's result marker and the summary of all of them.

- **Resumption**: a sequence is complete when its ``report.json`` (the pipeline's last output) parses AND the
  marker ``batch_result.json``, written atomically by the job after the pipeline returned, matches the
  sequence's path and resolved config (``read_result``).
- **Summary**: ``OUT/summary.{csv,json,md}``, one row per sequence plus totals, all written atomically.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.json import write_json

__all__ = ["BatchSummary", "SequenceResult", "read_result", "report_metrics", "write_summaries"]


MARKER_NAME = "batch_result.json"
"""Written atomically into a sequence's run directory after its pipeline finished: the completion mark."""
ERROR_NAME = "batch_error.json"
"""Written into a sequence's run directory when its last attempt failed: every attempt's error and traceback."""
REPORT_NAME = "report.json"
"""The pipeline's final output in a run directory."""
SUMMARY_NAMES = ("summary.csv", "summary.json", "summary.md")
SUMMARY_COLUMNS = ("name", "status", "frames", "wall_s", "ate_rmse_m", "error", "attempts", "cached", "path")


@dataclass
class SequenceResult:
    """One row of the summary."""

    name: str
    status: str
    """``ok`` or ``failed``."""
    path: str
    frames: int | None = None
    wall_s: float | None = None
    """Seconds the pipeline took on a worker (for a cached row: when it ran); all attempts for a failed row."""
    ate_rmse_m: float | None = None
    """ATE RMSE in metres; None without ground truth."""
    error: str | None = None
    """``Type: message`` of the last failed attempt; None when ok."""
    attempts: int = 0
    """Attempts made by this batch run (0: complete from an earlier run)."""
    cached: bool = False
    """True when an earlier run's complete result was reused and nothing ran."""
    retryable: bool = field(default=True, repr=False)

    def row(self) -> dict[str, Any]:
        return {key: getattr(self, key) for key in SUMMARY_COLUMNS}


@dataclass
class BatchSummary:
    """What a batch did: one ``SequenceResult`` per sequence (in spec order) and the summary files."""

    out_dir: Path
    sequences: list[SequenceResult]
    wall_s: float
    engine: str
    """``local: 2 workers x 1 thread`` or the scheduler address."""

    @property
    def ok(self) -> list[SequenceResult]:
        return [s for s in self.sequences if s.status == "ok"]

    @property
    def failed(self) -> list[SequenceResult]:
        return [s for s in self.sequences if s.status != "ok"]

    @property
    def all_ok(self) -> bool:
        return not self.failed

    @property
    def paths(self) -> dict[str, Path]:
        return {name.split(".")[1]: self.out_dir / name for name in SUMMARY_NAMES}

    def totals(self) -> dict[str, Any]:
        ates = [s.ate_rmse_m for s in self.ok if s.ate_rmse_m is not None]
        return {
            "sequences": len(self.sequences),
            "ok": len(self.ok),
            "failed": len(self.failed),
            "cached": sum(s.cached for s in self.sequences),
            "frames": sum(s.frames or 0 for s in self.ok),
            "work_s": round(sum(s.wall_s or 0.0 for s in self.sequences if not s.cached), 3),
            "wall_s": round(self.wall_s, 3),
            "ate_rmse_m_mean": sum(ates) / len(ates) if ates else None,
            "engine": self.engine,
        }


def read_result(run_dir: Path, fingerprint: str | None = None) -> dict[str, Any] | None:
    """The marker of a complete result in ``run_dir``, or None when the sequence must (re)run.

    Complete means: ``report.json`` exists and parses, and ``batch_result.json`` exists, parses, says ``ok``
    and (when ``fingerprint`` is given) was written for the same sequence path and resolved config.
    """
    try:
        marker = json.loads((run_dir / MARKER_NAME).read_text(encoding="utf-8"))
        json.loads((run_dir / REPORT_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(marker, dict) or marker.get("status") != "ok":
        return None
    if fingerprint is not None and marker.get("fingerprint") != fingerprint:
        return None
    return marker


def report_metrics(report: Mapping[str, Any]) -> dict[str, Any]:
    """``frames`` and ``ate_rmse_m`` (None without ground truth) from a pipeline report."""
    summary = report.get("summary") if isinstance(report.get("summary"), Mapping) else {}
    metrics = report.get("metrics") if isinstance(report.get("metrics"), Mapping) else {}
    frames = report.get("frames", summary.get("frames"))
    ate = metrics.get("ate") if isinstance(metrics.get("ate"), Mapping) else {}
    rmse = report.get("ate_rmse_m", ate.get("rmse_m", ate.get("rmse")))
    return {
        "frames": int(frames) if isinstance(frames, int | float) else None,
        "ate_rmse_m": float(rmse) if isinstance(rmse, int | float) and math.isfinite(rmse) else None,
    }


def one_line(exc: BaseException, limit: int = 500) -> str:
    """``Type: message`` on one line, at most ``limit`` characters (the traceback goes to the error file)."""
    text = " ".join(str(exc).split())
    line = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return line if len(line) <= limit else line[: limit - 3] + "..."


def write_summaries(summary: BatchSummary) -> dict[str, Path]:
    """``summary.csv``, ``summary.json`` (``{"sequences": [...], "totals": {...}}``) and ``summary.md``."""
    rows = [s.row() for s in summary.sequences]
    totals = summary.totals()
    paths = summary.paths
    write_json(paths["json"], {"sequences": rows, "totals": totals})
    atomic_write_text(paths["csv"], _csv(rows))
    atomic_write_text(paths["md"], _markdown(rows, totals))
    return paths


def _csv(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return buffer.getvalue()


def _markdown(rows: list[dict[str, Any]], totals: Mapping[str, Any]) -> str:
    def cell(value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.4f}" if abs(value) < 10 else f"{value:.1f}"
        return str(value).replace("|", "\\|")

    lines = ["# Batch summary", "", "| " + " | ".join(SUMMARY_COLUMNS) + " |", "|" + "---|" * len(SUMMARY_COLUMNS)]
    lines += ["| " + " | ".join(cell(row[k]) for k in SUMMARY_COLUMNS) + " |" for row in rows]
    lines += ["", "## Totals", "", "| total | value |", "|---|---|"]
    lines += [f"| {key} | {cell(value)} |" for key, value in totals.items()]
    return "\n".join(lines) + "\n"
