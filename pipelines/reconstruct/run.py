"""Reconstruction benchmark: ``recon run`` variants on real and synthetic sequences.

Each (dataset, variant) pair is one child process, so its peak memory (``os.wait4``'s ``ru_maxrss`` of that child)
and its timings do not leak into the others: ``python -m recon.cli run SEQ --out DIR --set ...`` for the recon
variants, ``gt_poses.py`` (recon's fusion at the ground-truth poses: the mesh reference) and ``open3d_system.py``
(Open3D 0.19's reconstruction system, run from its own environment). Glue only: everything is computed by ``recon``
(the pipeline, ``recon.stages.fuse``, ``recon.evaluate``, ``recon.evaluate.mesh``, ``recon.synthetic``) or by
Open3D's system; this script reads their outputs and writes the tables.

    python pipelines/reconstruct/run.py --out /work/bench/reconstruct --quick

writes ``results.json`` (every run's metrics, stage timings and report summary) and ``results.md`` (one
markdown table per dataset), both rewritten after every run so a cut-short benchmark leaves its rows.
"""

from __future__ import annotations

import argparse
import hashlib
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
from recon.config import ModelConfig
from recon.evaluate import (
    ate,
    mesh_accuracy_completeness,
    rotation_error_deg,
    rpe,
    trajectory_depth_scale,
    view_alignment,
)
from recon.io import open_sequence
from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.mesh import read_mesh
from recon.io.formats.trajectory import read_trajectory
from recon.model.precision import cpu_summary, precision_report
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
    "no-model-tracking": ["register.tracking.enabled=false"],
    "model-tracking-always": ["register.tracking.min_sequence_frames=0"],
    "odometry-chain": [
        "register.method=odometry-hybrid",
        "register.keyframes.every=1",
        "register.skip_edges=false",
        "register.refine.enabled=false",
        "loops.enabled=false",
        "train.steps=0",
    ],
    "sift": ["register.method=sift-refit", "train.steps=0"],
    "random-init": ["register.checkpoint=random-init", "train.steps=0"],
}
"""Recon variant name -> ``--set`` overrides on top of the default configuration."""

GT_POSES = "gt-poses"
"""recon's TSDF fusion at the ground-truth poses (``gt_poses.py``): the mesh reference of every dataset."""
OPEN3D_SYSTEM = "open3d-system"
"""Open3D 0.19's reconstruction system (``open3d_system.py``) in its own environment."""
OPEN3D_SYSTEM_NO_OPENCV = "open3d-system-no-opencv"
"""The same where OpenCV is not installed (``open3d_system.py --without-opencv``): no ORB + 5-point
initialisation of the pairs inside a fragment, much faster."""
ALL_VARIANTS = [GT_POSES, *VARIANTS, OPEN3D_SYSTEM, OPEN3D_SYSTEM_NO_OPENCV]
"""Every variant, in the order they run (gt-poses first: the others' mesh metrics need its mesh)."""

HERE = Path(__file__).resolve().parent
DEFAULT_OPEN3D_PYTHON = Path("/work/o3d19-venv/bin/python")
"""The open3d 0.19 environment (see README.md for how to create it); ``--open3d-python`` to change."""
GT_REFERENCE = "gt_poses_mesh"
"""Name of the mesh reference made by the gt-poses variant."""

SYNTHETIC_CONFIG = SyntheticConfig(n_frames=120, width=320, height=240)
MESH_THRESHOLD_M = 0.05
DEPTH_SCALE_GAPS = (5, 20)
"""Frame gaps of the pairs that check the ground truth's translations against the depth."""
DEPTH_SCALE_PAIRS = 50
SURFACE_SAMPLES = 200_000
STAGES = ("train", "register", "loops", "optimize", "fuse", "export")


@dataclass
class RunRow:
    """One (dataset, variant) run: what the table shows, plus the report's summary."""

    dataset: str
    variant: str
    overrides: list[str]
    kind: str = "recon"
    """``recon`` (a recon run variant), ``gt-poses`` or ``open3d-system``."""
    status: str = "ok"
    error: str = ""
    wall_s: float = 0.0
    peak_rss_mb: float | None = None
    report_peak_memory_mb: float | None = None
    frames: int | None = None
    ate_rmse_cm: float | None = None
    """After SE(3) alignment (Umeyama, no scale) onto the ground truth."""
    ate_sim3_rmse_cm: float | None = None
    """After Sim(3) alignment (Umeyama with scale); ``sim3_scale`` is that scale (estimate -> ground truth)."""
    sim3_scale: float | None = None
    ate_matched: int | None = None
    rpe_trans_rmse_cm: float | None = None
    rpe_rot_rmse_deg: float | None = None
    fps_excl_train: float | None = None
    stage_wall_s: dict[str, float] = field(default_factory=dict)
    stage_status: dict[str, str] = field(default_factory=dict)
    mesh: dict[str, dict[str, float]] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    """The gt-poses / open3d-system child's own report.json (timings per step, configuration, ...)."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for run dirs, results.json, results.md")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help=f"data root (default {DEFAULT_DATA})")
    parser.add_argument("--datasets", default="", help=f"comma list of: {', '.join(DATASETS)} (default all)")
    parser.add_argument("--variants", default="", help=f"comma list of: {', '.join(ALL_VARIANTS)} (default all)")
    parser.add_argument("--quick", action="store_true", help=f"leave out {', '.join(QUICK_SKIP)}")
    parser.add_argument(
        "--tables-only", action="store_true", help="rewrite results.md from OUT/results.json, run nothing"
    )
    parser.add_argument(
        "--merge",
        type=Path,
        nargs="+",
        default=None,
        metavar="DIR",
        help="run nothing: write OUT/results.{json,md} from these benchmark outputs' results.json (a later DIR's "
        "row replaces an earlier one's of the same dataset and variant)",
    )
    parser.add_argument(
        "--keep", action="store_true", help="reuse existing run dirs (cached stages) instead of rerunning"
    )
    parser.add_argument(
        "--open3d-python",
        type=Path,
        default=DEFAULT_OPEN3D_PYTHON,
        help=f"python of the open3d 0.19 environment for {OPEN3D_SYSTEM} (default {DEFAULT_OPEN3D_PYTHON})",
    )
    parser.add_argument(
        "--open3d-threads", type=int, default=2, help=f"OMP_NUM_THREADS of {OPEN3D_SYSTEM} (default 2, the cores here)"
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


@dataclass
class Bench:
    """What every run of one invocation shares."""

    out: Path
    keep: bool = False
    open3d_python: Path = DEFAULT_OPEN3D_PYTHON
    open3d_threads: int = 2


def _run_child(cmd: list[str], log: Path) -> tuple[int, float, float]:
    """Run ``cmd`` in a child process, output to ``log``; (exit status, wall seconds, the child's peak RSS in MiB).

    The peak is ``ru_maxrss`` from ``os.wait4`` on that child (Linux: the largest of it and the descendants it
    waited for).
    """
    start = time.perf_counter()
    with log.open("w") as handle:
        handle.write(" ".join(cmd) + "\n")
        handle.flush()
        proc = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    return proc.returncode, wall, usage.ru_maxrss / 1024.0  # Linux: KiB


def _git_head() -> str:
    """The code a run used: HEAD's commit, plus ``-dirty-<sha256 of git diff HEAD recon/>`` (first 8 hex digits)
    when recon/ has uncommitted changes (the working tree is shared: recon/ may change between runs)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True, check=True)
        diff = subprocess.run(["git", "diff", "HEAD", "--", "recon"], cwd=ROOT, capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "?"
    dirty = f"-dirty-{hashlib.sha256(diff.stdout).hexdigest()[:8]}" if diff.stdout.strip() else ""
    return head.stdout.strip()[:12] + dirty


def _references(sequence: Path, observed: np.ndarray | None) -> dict[str, np.ndarray]:
    """The synthetic set's true-surface references (empty for real sets; the gt-poses mesh is added later)."""
    if observed is None:
        return {}
    surface = read_mesh(sequence / "surface.ply")
    full = sample_surface((surface.vertices, surface.triangles), SURFACE_SAMPLES, seed=0)
    return {"observed_surface": observed, "full_surface": full}


def ground_truth_depth_scale(sequence: Path) -> dict[str, float]:
    """Per frame gap (``DEPTH_SCALE_GAPS``), the scale of the ground truth's translations that the frames' depth
    agrees with best (``recon.evaluate.trajectory_depth_scale``, up to ``DEPTH_SCALE_PAIRS`` pairs): 1 when the
    ground truth has the depth's metric scale."""
    seq = open_sequence(sequence)
    if seq.ground_truth is None:
        return {}
    return {
        str(gap): trajectory_depth_scale(seq, seq.ground_truth, gap, DEPTH_SCALE_PAIRS).scale
        for gap in DEPTH_SCALE_GAPS
        if len(seq) > gap
    }


def _trajectory_metrics(row: RunRow, sequence: Path, run_dir: Path) -> dict[str, np.ndarray]:
    """SE(3) and Sim(3) ATE (and, where the report had none, RPE over 1 frame) from ``run_dir/trajectory.tum``.

    Returns the rigid alignments (4, 4) that map the run's world frame onto the ground truth's: ``ate`` (the SE(3)
    ATE's, camera centres only) and ``view`` (``recon.evaluate.view_alignment``).
    """
    gt = open_sequence(sequence).ground_truth
    est = read_trajectory(run_dir / "trajectory.tum")
    se3 = ate(gt, est)
    sim3 = ate(gt, est, with_scale=True)
    if row.ate_rmse_cm is None:
        row.ate_rmse_cm = 100.0 * se3.rmse
    row.ate_matched = se3.matched
    row.ate_sim3_rmse_cm, row.sim3_scale = 100.0 * sim3.rmse, sim3.scale
    if row.rpe_trans_rmse_cm is None and len(est) > 1:
        r = rpe(gt, est, delta=1)
        row.rpe_trans_rmse_cm, row.rpe_rot_rmse_deg = 100.0 * r.trans_rmse, r.rot_rmse
    view = view_alignment(gt, est)
    row.extra["ate_vs_view_alignment_deg"] = float(rotation_error_deg(se3.alignment[:3, :3], view[:3, :3]))
    row.extra["ate_vs_view_alignment_m"] = float(np.linalg.norm(se3.alignment[:3, 3] - view[:3, 3]))
    return {"ate": se3.alignment, "view": view}


def _mesh_metrics(
    run_dir: Path, alignments: dict[str, np.ndarray], references: dict[str, np.ndarray]
) -> dict[str, dict[str, float]]:
    """Accuracy / completeness / F-score of the run's mesh against each reference, at MESH_THRESHOLD_M.

    The mesh is in the estimate's world frame; its vertices are moved onto the ground truth's with the SE(3)
    alignment ``recon.evaluate.ate`` computes for the ATE (the same one the SE(3) ATE numbers use): keys
    ``<reference>``; against the gt-poses mesh also with the ``view`` alignment: key ``<reference>/view``.
    """
    vertices = read_mesh(run_dir / "mesh.ply").vertices
    result = {}
    for align_name, align in alignments.items():
        pred = vertices @ align[:3, :3].T + align[:3, 3]
        for name, ref in references.items():
            if align_name == "ate":
                result[name] = mesh_accuracy_completeness(pred, ref, MESH_THRESHOLD_M)
            elif name == GT_REFERENCE:
                result[f"{name}/{align_name}"] = mesh_accuracy_completeness(pred, ref, MESH_THRESHOLD_M)
    return result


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


def _fill_from_child_report(row: RunRow, report: dict[str, Any]) -> None:
    """gt-poses / open3d-system: frames, fps, per-step seconds and peak memory from the child's report.json."""
    row.extra = report
    row.frames = report.get("frames")
    row.fps_excl_train = report.get("frames_per_second")
    if row.kind == GT_POSES:
        row.summary = {"frames_reconstructed": report.get("frames_fused"), "segments": 1}
        row.stage_wall_s["fuse"] = float(report.get("fuse_s") or 0.0)
    else:
        row.summary = {"frames_reconstructed": report.get("frames"), "fragments": report.get("fragments")}
        row.report_peak_memory_mb = row.peak_rss_mb  # the adapter process tree, conversion included
        row.peak_rss_mb = report.get("system_peak_rss_mb")  # run_system.py alone


def run_one(dataset: str, sequence: Path, variant: str, bench: Bench, references: dict[str, np.ndarray]) -> RunRow:
    """One run of ``variant`` on ``sequence`` into ``out/runs/<dataset>/<variant>``, with its metrics."""
    run_dir = bench.out / "runs" / dataset.replace("/", "__") / variant
    log = run_dir.parent / f"{variant}.log"
    if variant == GT_POSES:
        row = RunRow(dataset, variant, [], kind=GT_POSES)
        cmd = [sys.executable, str(HERE / "gt_poses.py"), str(sequence), "--out", str(run_dir)]
    elif variant in (OPEN3D_SYSTEM, OPEN3D_SYSTEM_NO_OPENCV):
        row = RunRow(dataset, variant, [f"OMP_NUM_THREADS={bench.open3d_threads}"], kind=OPEN3D_SYSTEM)
        cmd = [sys.executable, str(HERE / "open3d_system.py"), str(sequence), "--out", str(run_dir)]
        cmd += ["--open3d-python", str(bench.open3d_python), "--threads", str(bench.open3d_threads)]
        cmd += ["--without-opencv"] if variant == OPEN3D_SYSTEM_NO_OPENCV else []
    else:
        row = RunRow(dataset, variant, VARIANTS[variant])
        cmd = [sys.executable, "-m", "recon.cli", "run", str(sequence), "--out", str(run_dir)]
        for item in row.overrides:
            cmd += ["--set", item]
    if run_dir.exists() and not bench.keep:
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    git_head = _git_head()
    code, row.wall_s, row.peak_rss_mb = _run_child(cmd, log)
    report_path = run_dir / "report.json"
    if code != 0 or not report_path.is_file() or not (run_dir / "mesh.ply").is_file():
        row.status, row.error = "failed", f"exit {code}; see {log}"
        if report_path.is_file() and row.kind != "recon":
            row.extra = json.loads(report_path.read_text())
        row.extra["git_head"] = git_head
        return row
    report = json.loads(report_path.read_text())
    if row.kind == "recon":
        _fill_from_report(row, report)
    else:
        _fill_from_child_report(row, report)
    row.extra["git_head"] = git_head
    try:
        alignments = _trajectory_metrics(row, sequence, run_dir)
        refs = {k: v for k, v in references.items() if not (variant == GT_POSES and k == GT_REFERENCE)}
        row.mesh = _mesh_metrics(run_dir, alignments, refs)
    except (OSError, ValueError) as exc:
        row.error = f"metrics: {exc}"
    if variant == GT_POSES:
        references[GT_REFERENCE] = read_mesh(run_dir / "mesh.ply").vertices
    return row


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def _code(git_head: str | None) -> str:
    """``git_head`` shortened for the table: 7 hex digits of HEAD, ``+<diff hash>`` for uncommitted recon/ changes."""
    if not git_head or git_head == "?":
        return "-"
    head, _, diff = git_head.partition("-dirty-")
    return head[:7] + (f"+{diff}" if diff else "")


def _stage_cells(r: RunRow) -> list[str]:
    if r.kind == OPEN3D_SYSTEM:
        return ["-"] * len(STAGES)
    if r.kind == GT_POSES:
        return [_fmt(r.stage_wall_s.get("fuse"), ".1f") if s == "fuse" else "-" for s in STAGES]
    return ["skip" if r.stage_status.get(s) == "skipped" else _fmt(r.stage_wall_s.get(s), ".1f") for s in STAGES]


def format_markdown(rows: list[RunRow], meta: dict[str, Any]) -> str:
    """results.md: per dataset a run table, the Open3D system's steps and the mesh metrics."""
    lines = [
        "# Reconstruction benchmark",
        "",
        f"recon {meta['recon_version']}, {meta['machine']}, {meta['cpus']} CPUs, started {meta['started']}.",
        cpu_summary(meta["cpu"]) if "cpu" in meta else "CPU: not recorded",
        "Stage columns are wall seconds; fps = frames / (sum of non-train stage seconds) from report.json",
        f"({GT_POSES}: frames / fuse seconds; {OPEN3D_SYSTEM}: frames / run_system.py wall seconds);",
        "total s is the whole child process (imports included); peak RSS is its ru_maxrss",
        f"({OPEN3D_SYSTEM}: run_system.py's). ATE / RPE cover the main segment only (frames in main segment);",
        "ATE SE3 after a rigid alignment, ATE Sim3 after a similarity alignment with the scale shown.",
        "code: the commit the run used, +hash of the uncommitted recon/ diff (the working tree is shared).",
        "",
    ]
    for dataset in dict.fromkeys(r.dataset for r in rows):
        group = [r for r in rows if r.dataset == dataset]
        frames = next((r.frames for r in group if r.frames), None)
        lines += [f"## {dataset}" + (f" ({frames} frames)" if frames else ""), ""]
        depth_scale = meta.get("ground_truth_depth_scale", {}).get(dataset)
        if depth_scale:
            found = ", ".join(f"{v:.3f} for pairs {gap} frames apart" for gap, v in depth_scale.items())
            lines += [
                f"Ground truth against the depth: the frames' depth agrees best with the ground truth's translations "
                f"scaled by {found} (1: the ground truth has the depth's metric scale).",
                "",
            ]
        head = ["variant", "ATE SE3 cm", "ATE Sim3 cm", "Sim3 scale", "RPE cm", "RPE deg", "frames in main segment"]
        head += ["segments", "loops kept", *STAGES, "total s", "fps (no train)", "peak RSS MiB", "code"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in group:
            if r.status != "ok":
                lines.append(f"| {r.variant} | {r.status}: {r.error} |" + " |" * (len(head) - 2))
                continue
            cells = [
                r.variant,
                _fmt(r.ate_rmse_cm),
                _fmt(r.ate_sim3_rmse_cm),
                _fmt(r.sim3_scale, ".3f"),
                _fmt(r.rpe_trans_rmse_cm),
                _fmt(r.rpe_rot_rmse_deg),
                f"{r.summary.get('frames_reconstructed', '-')}/{r.frames}",
                str(r.summary.get("segments", "-")),
                str(r.summary.get("loops_kept", "-")),
                *_stage_cells(r),
                _fmt(r.wall_s, ".1f"),
                _fmt(r.fps_excl_train, ".1f"),
                _fmt(r.peak_rss_mb, ".0f"),
                _code(r.extra.get("git_head")),
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
        systems = [r for r in group if r.kind == OPEN3D_SYSTEM and r.extra]
        if systems:
            lines += [
                f"{OPEN3D_SYSTEM} steps (wall seconds as run_system.py prints them; convert = writing its PNG input):",
                "",
                "| variant | convert | make | register | refine | integrate | run_system.py s | fragments | OpenCV | "
                "open3d | threads |",
                "|---|---|---|---|---|---|---|---|---|---|---|",
            ]
            for r in systems:
                e, steps = r.extra, r.extra.get("step_s", {})
                step_cells = [_fmt(steps.get(k), ".1f") for k in ("make", "register", "refine", "integrate")]
                lines.append(
                    f"| {r.variant} | {_fmt(e.get('convert_s'), '.1f')} | " + " | ".join(step_cells) + " | "
                    f"{_fmt(e.get('system_wall_s'), '.1f')} | {e.get('fragments', '-')} | "
                    f"{'yes' if e.get('opencv_detected') else 'no'} | {e.get('open3d_version', '-')} | "
                    f"{e.get('omp_num_threads', '-')} |"
                )
            lines.append("")
        if any(r.mesh for r in group):
            lines += [
                "Mesh vs references, run mesh vertices moved by the SE(3) ATE alignment (`/view`: by the view",
                f"alignment, orientation included), threshold {MESH_THRESHOLD_M * 100:.0f} cm:",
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


def merge_results(out: Path, sources: list[Path]) -> None:
    """``OUT/results.{json,md}`` from several outputs' ``results.json``: rows keyed by (dataset, variant), a later
    source replacing an earlier one; datasets and variants in the benchmark's order. Each row keeps its source
    (``extra.source``); the sources' meta are kept under ``meta.sources``."""
    rows: dict[tuple[str, str], RunRow] = {}
    metas = []
    for source in sources:
        data = json.loads((source / "results.json").read_text())
        metas.append({"path": str(source), **data["meta"]})
        for r in data["runs"]:
            row = RunRow(**r)
            row.extra["source"] = str(source)
            rows[(row.dataset, row.variant)] = row
    dataset_order = {d: k for k, d in enumerate(DATASETS)}
    variant_order = {v: k for k, v in enumerate(ALL_VARIANTS)}
    ordered = sorted(rows.values(), key=lambda r: (dataset_order.get(r.dataset, 99), variant_order.get(r.variant, 99)))
    meta = {**metas[0], "started": ", ".join(m["started"] for m in metas), "sources": metas}
    meta["ground_truth_depth_scale"] = {k: v for m in metas for k, v in m.get("ground_truth_depth_scale", {}).items()}
    out.mkdir(parents=True, exist_ok=True)
    write_results(out, ordered, meta)


def main(argv: list[str] | None = None) -> int:
    """Run the selected variants on the selected datasets; exit 1 when any run failed."""
    args = parse_args(argv)
    names = [d for d in DATASETS if not (args.quick and d in QUICK_SKIP)]
    datasets = _select(args.datasets, names, "datasets")
    chosen = set(_select(args.variants, ALL_VARIANTS, "variants"))
    if chosen:
        chosen.add(GT_POSES)  # every other variant's mesh metrics need the ground-truth-pose mesh
    variants = [v for v in ALL_VARIANTS if v in chosen]
    out: Path = args.out.resolve()
    if args.merge:
        merge_results(out, [d.resolve() for d in args.merge])
        return 0
    if args.tables_only:
        data = json.loads((out / "results.json").read_text())
        write_results(out, [RunRow(**r) for r in data["runs"]], data["meta"])
        return 0
    out.mkdir(parents=True, exist_ok=True)
    bench = Bench(out, args.keep, args.open3d_python, args.open3d_threads)
    meta = {
        "recon_version": getattr(recon, "__version__", "?"),
        "machine": platform.platform(),
        "cpu": precision_report(ModelConfig.precision),
        "cpus": os.cpu_count(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
        "variants": {v: VARIANTS.get(v, []) for v in variants},
        "open3d_python": str(args.open3d_python) if {OPEN3D_SYSTEM, OPEN3D_SYSTEM_NO_OPENCV} & set(variants) else None,
        "load_average_start": os.getloadavg(),
        "git_head": _git_head(),
    }
    print(cpu_summary(meta["cpu"]), flush=True)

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
        references = _references(sequence, observed)
        meta.setdefault("ground_truth_depth_scale", {})[dataset] = ground_truth_depth_scale(sequence)
        for variant in variants:
            print(
                f"[{time.strftime('%H:%M:%S')}] {dataset} / {variant} (load {os.getloadavg()[0]:.1f}) ...", flush=True
            )
            row = run_one(dataset, sequence, variant, bench, references)
            row.extra["load_average_after"] = os.getloadavg()
            print(
                f"    {row.status} {row.wall_s:.1f} s, ATE SE3 {_fmt(row.ate_rmse_cm)} cm, Sim3 "
                f"{_fmt(row.ate_sim3_rmse_cm)} cm (scale {_fmt(row.sim3_scale, '.3f')}), "
                f"peak {_fmt(row.peak_rss_mb, '.0f')} MiB {row.error}",
                flush=True,
            )
            rows.append(row)
            write_results(out, rows, meta)
            if variant == GT_POSES and row.status != "ok":
                print(
                    f"    no {GT_REFERENCE} reference for {dataset}: mesh metrics only against the others", flush=True
                )
    meta["load_average_end"] = os.getloadavg()
    write_results(out, rows, meta)
    failed = [r for r in rows if r.status != "ok"]
    for r in failed:
        print(f"FAILED {r.dataset} / {r.variant}: {r.error}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
