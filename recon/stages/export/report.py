"""The run's report: ``build_report`` assembles report.json's dict from the stage results, ``write_report``
writes config.yaml, report.json and report.html.

report.json is the same for the same stage results, except its ``invocation`` section (which stages ran or
were cached this time, peak memory, the machine). Sections: ``summary`` (counts of frames, keyframes, edges,
loops, mesh size, the share of depth left out of the mesh as moving, throughput), ``timings`` (compute seconds per
stage), ``metrics`` and ``depth_check`` (the export stage's), ``loops`` (one row per loop candidate), ``failures``,
``color_registration``, ``segments``, ``edges`` (per edge kind: counts, overlap, the methods whose poses won),
``keyframe_edges`` (each keyframe edge's i, j, kind and winning method), ``train``. report.html shows them, with the
mesh views and plots of ``recon.stages.export.figures`` (``write_report``'s ``pictures``).
"""

from __future__ import annotations

import logging
import resource
import sys
from collections.abc import Mapping
from collections.abc import Sequence as SequenceABC
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.json import write_json
from recon.model.precision import precision_report
from recon.stages.export.html import Picture, write_report_html
from recon.stages.export.trust import assess_trust

if TYPE_CHECKING:
    from recon.stages.loops import LoopsResult
    from recon.stages.optimize import OptimizeResult
    from recon.stages.prepare import PreparedSequence
    from recon.stages.register import RegisterResult

__all__ = ["StageRun", "build_report", "write_report"]

logger = logging.getLogger(__name__)


class StageRun(Protocol):
    """What one stage did in this invocation (``recon.pipeline.StageRecord``)."""

    name: str
    status: str
    seconds: float
    wall_seconds: float


def build_report(
    prepared: PreparedSequence,
    results: Mapping[str, Any],
    stages: SequenceABC[StageRun],
    method: str,
    train_skipped: str | None,
    precision: str,
) -> dict[str, Any]:
    """report.json's dict.

    results: stage name -> result (``register``, ``loops``, ``optimize``, ``fuse`` as (mesh, stats),
    ``export``, and ``train`` unless ``train_skipped`` says why it did not run). stages: this invocation's
    records, in stage order. method: the pairwise method's name. precision: ``model.precision``.
    """
    seq = prepared.sequence
    register: RegisterResult = results["register"]
    loops: LoopsResult = results["loops"]
    optimized: OptimizeResult = results["optimize"]
    _, fuse_stats = results["fuse"]
    export = results["export"]
    timings = {s.name: s.seconds for s in stages if s.status != "skipped"}
    pipeline_seconds = sum(v for k, v in timings.items() if k != "train")
    loop_rows = optimized.loops
    kept = sum(bool(r["accepted"]) for r in loop_rows)
    counts = register.counts
    summary = {
        "sequence": seq.name,
        "format": seq.format,
        "source": seq.source,
        "frames": len(seq),
        "frames_reconstructed": len(optimized.main_frames),
        "keyframes": len(register.keyframes),
        "segments": len(optimized.segments),
        "main_segment": optimized.main_segment,
        "edges_odometry": counts.get("odometry", 0),
        "edges_skip": counts.get("skip", 0),
        "edges_bridge": counts.get("bridge", 0),
        "edges_refined": int(sum(e.refined for e in register.edges)),
        "loop_candidates": loops.candidates,
        "loops_kept": kept,
        "loops_rejected": len(loop_rows) - kept,
        "skip_edges_rejected": sum(not r["accepted"] for r in optimized.skip),
        "frames_fused": fuse_stats.get("frames", 0),
        "mesh_vertices": fuse_stats.get("vertices", 0),
        "mesh_triangles": fuse_stats.get("triangles", 0),
        "moving_depth_share": float(fuse_stats.get("moving_share", 0.0)),
        "frames_per_second": len(seq) / pipeline_seconds if pipeline_seconds > 0 else None,
        "method": method,
    }
    report = {
        "title": f"recon run: {seq.name}",
        "summary": summary,
        "timings": timings,
        "metrics": export.get("metrics", {}),
        "depth_check": export.get("depth_check", {}),
        "loops": loop_rows,
        "failures": prepared.failures + register.failures + _fuse_failures(fuse_stats, register.failures),
        "color_registration": prepared.color_registration,
        "undistortion": prepared.undistortion,
        "segments": optimized.segments,
        "edges": _edge_summary(register),
        "keyframe_edges": [{"i": e.i, "j": e.j, "kind": e.kind, "method": e.method or e.kind} for e in register.edges],
        "train": _train_report(results.get("train"), train_skipped),
        "invocation": {
            "stages": {s.name: {"status": s.status, "wall_s": s.wall_seconds} for s in stages},
            "peak_memory_mb": _peak_memory_mb(),
            "machine": precision_report(precision),
        },
    }
    report["trust"] = assess_trust(report)
    return report


def write_report(
    out_dir: Path,
    report: dict[str, Any],
    config_yaml: str,
    images: dict[str, Path],
    pictures: tuple[SequenceABC[Picture], SequenceABC[Picture]] = ((), ()),
) -> list[Path]:
    """config.yaml (the resolved configuration), report.json and report.html in ``out_dir``.

    images: caption -> image file shown among the plots (when it exists); pictures: the page's mesh views
    and plots (``recon.stages.export.figures.report_pictures``). Every image is embedded in the page.
    """
    config_path = out_dir / "config.yaml"
    atomic_write_text(config_path, config_yaml)
    json_path = write_json(out_dir / "report.json", report)
    views, plots = pictures
    files = {k: v for k, v in images.items() if v.is_file()}
    html_path = write_report_html(out_dir / "report.html", report, files, views=views, plots=plots)
    return [config_path, json_path, html_path]


def _train_report(result: Any, skipped: str | None) -> dict[str, Any]:
    """The train stage's section: why it was skipped, or what it did (a ``recon.train.adapt.AdaptResult``)."""
    if skipped is not None:
        return {"skipped": True, "reason": skipped}
    return {
        "steps": result.steps,
        "init": result.init,
        "pairs": len(result.pairs),
        "frame_gap": result.frame_gap,
        "gap_pass_rates": result.gap_pass_rates,
        "budget_seconds": result.budget_seconds,
        "before": result.before,
        "after": result.after,
        "adopted": result.adopted,
        "reason": result.reason,
    }


def _fuse_failures(fuse_stats: dict[str, Any], reported: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Report entries for the frames the fuse stage could not decode (fused as blank) that the register stage
    did not already report."""
    known = {f["frames"][0] for f in reported if f["kind"] == "unreadable"}
    return [
        {"kind": "unreadable", "frames": [int(f), int(f)], "reason": reason, "stage": "fuse"}
        for f, reason in fuse_stats.get("unreadable", {}).items()
        if int(f) not in known
    ]


def _edge_summary(register: RegisterResult) -> dict[str, Any]:
    """Per kind: count, refined count, the depth overlap (``quality`` min / median) of the keyframe edges, and how
    many edges each method's pose won (``methods``)."""
    out: dict[str, Any] = {}
    for kind in ("odometry", "skip", "bridge"):
        edges = [e for e in register.edges if e.kind == kind]
        row: dict[str, Any] = {"count": len(edges), "refined": int(sum(e.refined for e in edges))}
        if edges and kind != "bridge":
            quality = np.array([e.overlap for e in edges])
            row.update(quality_min=float(quality.min()), quality_median=float(np.median(quality)))
            methods = [e.method for e in edges if e.method]
            row["methods"] = {m: methods.count(m) for m in sorted(set(methods))}
        row["failed"] = int(register.counts.get(f"{kind}_failed", 0))
        out[kind] = row
    return out


def _peak_memory_mb() -> float:
    """Peak resident memory of this process, MB (Linux reports KB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024.0 * 1024.0) if sys.platform == "darwin" else peak / 1024.0
