"""Reconstruction benchmark: ``recon run`` variants on real and synthetic sequences.

Each (dataset, variant) pair is one ``python -m recon.cli run SEQ --out DIR --set ...`` subprocess, so its
peak memory (``os.wait4``'s ``ru_maxrss`` of that child alone) and its timings do not leak into the others.
Glue only: everything is computed by ``recon`` (the pipeline, ``recon.evaluate.ate``, ``recon.meshmetrics``,
``recon.synthetic``); this script reads ``report.json`` and writes the tables.

    python pipelines/reconstruct/run.py --out /work/bench/reconstruct --quick

writes ``results.json`` (every run's metrics, stage timings and report summary) and ``results.md`` (one
markdown table per dataset), both rewritten after every run so a cut-short benchmark leaves its rows.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import recon
from recon.evaluate import ate
from recon.io import open_sequence
from recon.io.atomic import atomic_write_text
from recon.io.mesh import read_mesh
from recon.io.trajectory import read_trajectory
from recon.meshmetrics import mesh_accuracy_completeness
from recon.synthetic import SyntheticConfig, render_sequence, sample_surface, write_synthetic

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ROOT.parent / "shared" / "data"

SYNTHETIC = "synthetic"
"""The dataset name of the synthetic sequence, rendered into ``OUT/data/synthetic``."""

DATASETS: dict[str, str | None] = {
    "7scenes-redkitchen": "7scenes-redkitchen",
    "sun3d-studyroom/fragment-1-rgbd-frames": "sun3d-studyroom/fragment-1-rgbd-frames",
    "sun3d-studyroom/fragment-2-rgbd-frames": "sun3d-studyroom/fragment-2-rgbd-frames",
    "tum-fr1-desk-9": "tum-fr1-desk-9",
    SYNTHETIC: None,
}
"""Dataset name -> folder under the data root (None: rendered by ``recon.synthetic``)."""

QUICK_SKIP = ("7scenes-redkitchen",)
"""Datasets ``--quick`` leaves out (1000 frames)."""

VARIANTS: dict[str, list[str]] = {
    "full": [],
    "no-loops": ["loops.enabled=false"],
    "no-train": ["train.steps=0"],
    "odometry-chain": [
        "register.method=odometry-hybrid",
        "register.keyframe_every=1",
        "register.skip_edges=false",
        "register.refine=false",
        "loops.enabled=false",
        "train.steps=0",
    ],
    "sift": ["register.method=sift-refit", "train.steps=0"],
}
"""Variant name -> ``--set`` overrides on top of the default configuration."""

SYNTHETIC_CONFIG = SyntheticConfig(n_frames=120, width=320, height=240)
MESH_THRESHOLD_M = 0.05
SURFACE_SAMPLES = 200_000
STAGES = ("train", "register", "loops", "optimize", "fuse", "export")


@dataclass
class RunRow:
    """One (dataset, variant) run: what the table shows, plus the report's summary."""

    dataset: str
    variant: str
    overrides: list[str]
    status: str = "ok"
    error: str = ""
    wall_s: float = 0.0
    peak_rss_mb: float | None = None
    report_peak_memory_mb: float | None = None
    frames: int | None = None
    ate_rmse_cm: float | None = None
    rpe_trans_rmse_cm: float | None = None
    rpe_rot_rmse_deg: float | None = None
    fps_excl_train: float | None = None
    stage_wall_s: dict[str, float] = field(default_factory=dict)
    stage_status: dict[str, str] = field(default_factory=dict)
    mesh: dict[str, dict[str, float]] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for run dirs, results.json, results.md")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help=f"data root (default {DEFAULT_DATA})")
    parser.add_argument("--datasets", default="", help=f"comma list of: {', '.join(DATASETS)} (default all)")
    parser.add_argument("--variants", default="", help=f"comma list of: {', '.join(VARIANTS)} (default all)")
    parser.add_argument("--quick", action="store_true", help=f"leave out {', '.join(QUICK_SKIP)}")
    parser.add_argument(
        "--tables-only", action="store_true", help="rewrite results.md from OUT/results.json, run nothing"
    )
    parser.add_argument(
        "--keep", action="store_true", help="reuse existing run dirs (cached stages) instead of rerunning"
    )
    return parser.parse_args(argv)


def _select(text: str, known: list[str], what: str) -> list[str]:
    if not text:
        return known
    chosen = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in chosen if s not in known]
    if unknown:
        raise SystemExit(f"unknown {what}: {', '.join(unknown)} (known: {', '.join(known)})")
    return chosen


def _run_cli(sequence: Path, run_dir: Path, overrides: list[str], log: Path) -> tuple[int, float, float]:
    """Run ``recon run`` in a child process; (exit status, wall seconds, the child's peak RSS in MiB)."""
    cmd = [sys.executable, "-m", "recon.cli", "run", str(sequence), "--out", str(run_dir)]
    for item in overrides:
        cmd += ["--set", item]
    start = time.perf_counter()
    with log.open("w") as handle:
        handle.write(" ".join(cmd) + "\n")
        handle.flush()
        proc = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    return proc.returncode, wall, usage.ru_maxrss / 1024.0  # Linux: KiB


def _mesh_metrics(sequence: Path, run_dir: Path, observed: np.ndarray) -> dict[str, dict[str, float]]:
    """Accuracy / completeness / F-score of the run's mesh against the true surface, at MESH_THRESHOLD_M.

    The mesh is in the estimate's world frame; it is moved onto the ground truth's with the SE(3) alignment
    ``recon.evaluate.ate`` computes for the ATE (the same one the ATE numbers use).
    """
    gt = open_sequence(sequence).ground_truth
    est = read_trajectory(run_dir / "trajectory.tum")
    align = ate(gt, est).alignment
    vertices = read_mesh(run_dir / "mesh.ply").vertices
    pred = vertices @ align[:3, :3].T + align[:3, 3]
    surface = read_mesh(sequence / "surface.ply")
    full = sample_surface((surface.vertices, surface.triangles), SURFACE_SAMPLES, seed=0)
    return {
        "observed_surface": mesh_accuracy_completeness(pred, observed, MESH_THRESHOLD_M),
        "full_surface": mesh_accuracy_completeness(pred, full, MESH_THRESHOLD_M),
    }


def _fill_from_report(row: RunRow, report: dict[str, Any]) -> None:
    metrics = report.get("metrics", {})
    summary = report.get("summary", {})
    invocation = report.get("invocation", {})
    row.summary = summary
    row.frames = summary.get("frames")
    row.fps_excl_train = summary.get("frames_per_second")
    row.report_peak_memory_mb = invocation.get("peak_memory_mb")
    if "ate" in metrics:
        row.ate_rmse_cm = 100.0 * metrics["ate"]["rmse_m"]
    if "rpe" in metrics:
        row.rpe_trans_rmse_cm = 100.0 * metrics["rpe"]["trans_rmse_m"]
        row.rpe_rot_rmse_deg = metrics["rpe"]["rot_rmse_deg"]
    for name, entry in invocation.get("stages", {}).items():
        row.stage_wall_s[name] = float(entry.get("wall_s") or 0.0)
        row.stage_status[name] = str(entry.get("status"))


def run_one(dataset: str, sequence: Path, variant: str, out: Path, keep: bool, observed: np.ndarray | None) -> RunRow:
    """One ``recon run`` of ``variant`` on ``sequence`` into ``out/runs/<dataset>/<variant>``."""
    overrides = VARIANTS[variant]
    row = RunRow(dataset, variant, overrides)
    run_dir = out / "runs" / dataset.replace("/", "__") / variant
    if run_dir.exists() and not keep:
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    code, row.wall_s, row.peak_rss_mb = _run_cli(sequence, run_dir, overrides, run_dir.parent / f"{variant}.log")
    report_path = run_dir / "report.json"
    if code != 0 or not report_path.is_file():
        row.status, row.error = "failed", f"exit {code}; see {run_dir.parent / f'{variant}.log'}"
        return row
    _fill_from_report(row, json.loads(report_path.read_text()))
    if observed is not None:
        try:
            row.mesh = _mesh_metrics(sequence, run_dir, observed)
        except (OSError, ValueError) as exc:
            row.error = f"mesh metrics: {exc}"
    return row


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def format_markdown(rows: list[RunRow], meta: dict[str, Any]) -> str:
    """results.md: one table per dataset (and a mesh table for the synthetic one)."""
    lines = [
        "# Reconstruction benchmark",
        "",
        f"recon {meta['recon_version']}, {meta['machine']}, {meta['cpus']} CPUs, started {meta['started']}.",
        "Stage columns are wall seconds; fps = frames / (sum of non-train stage seconds) from report.json;",
        "total s is the whole `recon run` child process (imports included); peak RSS is its ru_maxrss.",
        "ATE / RPE cover the main segment only (frames in main segment).",
        "",
    ]
    for dataset in dict.fromkeys(r.dataset for r in rows):
        group = [r for r in rows if r.dataset == dataset]
        frames = next((r.frames for r in group if r.frames), None)
        lines += [f"## {dataset}" + (f" ({frames} frames)" if frames else ""), ""]
        head = ["variant", "ATE RMSE cm", "RPE cm", "RPE deg", "frames in main segment", "segments", "loops kept"]
        head += [*STAGES, "total s", "fps (no train)", "peak RSS MiB"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in group:
            if r.status != "ok":
                lines.append(f"| {r.variant} | {r.status}: {r.error} |" + " |" * (len(head) - 2))
                continue
            stages = [
                "skip" if r.stage_status.get(s) == "skipped" else _fmt(r.stage_wall_s.get(s), ".1f") for s in STAGES
            ]
            cells = [
                r.variant,
                _fmt(r.ate_rmse_cm),
                _fmt(r.rpe_trans_rmse_cm),
                _fmt(r.rpe_rot_rmse_deg),
                f"{r.summary.get('frames_reconstructed', '-')}/{r.frames}",
                str(r.summary.get("segments", "-")),
                str(r.summary.get("loops_kept", "-")),
                *stages,
                _fmt(r.wall_s, ".1f"),
                _fmt(r.fps_excl_train, ".1f"),
                _fmt(r.peak_rss_mb, ".0f"),
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        if any(r.mesh for r in group):
            lines += [
                f"Mesh vs the true surface (aligned by the ATE's SE(3)), threshold {MESH_THRESHOLD_M * 100:.0f} cm:",
                "",
                "| variant | reference | accuracy cm | completeness cm | precision | recall | F-score |",
                "|---|---|---|---|---|---|---|",
            ]
            for r in group:
                for ref, m in r.mesh.items():
                    lines.append(
                        f"| {r.variant} | {ref} | {m['accuracy'] * 100:.2f} | {m['completeness'] * 100:.2f} | "
                        f"{m['precision']:.3f} | {m['recall']:.3f} | {m['fscore']:.3f} |"
                    )
            lines.append("")
    return "\n".join(lines)


def write_results(out: Path, rows: list[RunRow], meta: dict[str, Any]) -> None:
    """(Re)write results.json and results.md."""
    data = {"meta": meta, "runs": [r.__dict__ for r in rows]}
    atomic_write_text(out / "results.json", json.dumps(data, indent=2, default=float) + "\n")
    atomic_write_text(out / "results.md", format_markdown(rows, meta) + "\n")


def main(argv: list[str] | None = None) -> int:
    """Run the selected variants on the selected datasets; exit 1 when any run failed."""
    args = parse_args(argv)
    names = [d for d in DATASETS if not (args.quick and d in QUICK_SKIP)]
    datasets = _select(args.datasets, names, "datasets")
    variants = _select(args.variants, list(VARIANTS), "variants")
    out: Path = args.out.resolve()
    if args.tables_only:
        data = json.loads((out / "results.json").read_text())
        write_results(out, [RunRow(**r) for r in data["runs"]], data["meta"])
        return 0
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "recon_version": getattr(recon, "__version__", "?"),
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "variants": {v: VARIANTS[v] for v in variants},
    }
    rows: list[RunRow] = []
    for dataset in datasets:
        observed = None
        folder = DATASETS[dataset]
        if folder is None:
            sequence = out / "data" / SYNTHETIC
            if not (sequence / "surface.ply").is_file():
                write_synthetic(sequence, SYNTHETIC_CONFIG)
            observed = render_sequence(SYNTHETIC_CONFIG).observed_points(stride=4)
            meta["synthetic"] = {k: getattr(SYNTHETIC_CONFIG, k) for k in ("n_frames", "width", "height", "seed")}
        else:
            sequence = (args.data / folder).resolve()
        for variant in variants:
            print(f"[{time.strftime('%H:%M:%S')}] {dataset} / {variant} ...", flush=True)
            row = run_one(dataset, sequence, variant, out, args.keep, observed)
            print(
                f"    {row.status} {row.wall_s:.1f} s, ATE {_fmt(row.ate_rmse_cm)} cm, "
                f"peak {_fmt(row.peak_rss_mb, '.0f')} MiB {row.error}",
                flush=True,
            )
            rows.append(row)
            write_results(out, rows, meta)
    failed = [r for r in rows if r.status != "ok"]
    for r in failed:
        print(f"FAILED {r.dataset} / {r.variant}: {r.error}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
