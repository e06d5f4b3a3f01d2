"""Robustness benchmark: recon run on subsampled, rolled and blurred shared sequences and on stressed synthetic rooms.

The shared real sequences at full rate and subsampled (keyframe-only recordings of the same scenes), each also
rolled (the camera swinging about its optical axis) and motion-blurred (as by a faster camera), the synthetic room
without and with moving objects and at fast rotation; ATE against the full-rate run, mesh F-score, the trust
verdict.

Each run is one child process, ``python -m recon.cli run SEQ --out DIR [--set input.step=N] [--set ...]``, in the
default configuration unless ``--set`` names a variant. Glue only: ATE from ``recon.evaluate``, mesh metrics from
``recon.evaluate.mesh``, the trust verdict from report.json's ``trust`` section (or, where the report has none,
``recon.stages.export.trust.assess_trust`` of the report), the synthetic and stressed sets from ``recon.synthetic``,
the real sets' mesh reference from ``pipelines/reconstruct/gt_poses.py`` (fusion at the ground-truth poses).

    python pipelines/robustness/run.py --out /work/bench/robustness --quick

writes ``results.json`` (every row) and ``results.md`` (the table and the trust findings), both rewritten after
every run so a cut-short benchmark keeps its finished rows.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from recon.config import InputConfig, ModelConfig
from recon.evaluate import ate, mesh_accuracy_completeness, view_alignment
from recon.io import open_sequence
from recon.io.convert import convert_sequence
from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.mesh import read_mesh
from recon.io.formats.trajectory import read_trajectory
from recon.model.precision import cpu_summary, precision_report
from recon.stages.export.trust import assess_trust
from recon.stages.prepare import apply_color_registration
from recon.synthetic import (
    SyntheticConfig,
    motion_blurred_sequence,
    render_sequence,
    roll_schedule,
    rolled_sequence,
    sample_surface,
    walkers_sequence,
    write_synthetic,
)
from recon.types import Trajectory

ROOT = Path(__file__).resolve().parents[2]
RECONSTRUCT = ROOT / "pipelines" / "reconstruct"


def _load_reconstruct() -> Any:
    """pipelines/reconstruct/run.py as a module (not a package; its name would clash with this ``run``)."""
    spec = importlib.util.spec_from_file_location("reconstruct_run", RECONSTRUCT / "run.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


_reconstruct = _load_reconstruct()
run_child = _reconstruct._run_child
"""(exit status, wall seconds, peak RSS MiB) of one child process, output to a log (pipelines/reconstruct)."""
git_head = _reconstruct._git_head
select = _reconstruct._select
"""The names of a comma list, each checked against the known ones (all of them for an empty list)."""
DEFAULT_DATA: Path = _reconstruct.DEFAULT_DATA
MESH_THRESHOLD_M: float = _reconstruct.MESH_THRESHOLD_M
SURFACE_SAMPLES: int = _reconstruct.SURFACE_SAMPLES
SYNTHETIC_CONFIG: SyntheticConfig = _reconstruct.SYNTHETIC_CONFIG
"""120 frames at 320 x 240, seed 0, as pipelines/reconstruct renders it."""

REAL: dict[str, str] = {
    "7scenes-redkitchen": "7scenes-redkitchen",
    "sun3d-studyroom/fragment-1-rgbd-frames": "sun3d-studyroom/fragment-1-rgbd-frames",
    "sun3d-studyroom/fragment-2-rgbd-frames": "sun3d-studyroom/fragment-2-rgbd-frames",
    "tum-fr1-desk-9": "tum-fr1-desk-9",
}
"""Real dataset name -> folder under the data root; each runs at full rate and subsampled."""

STRESSES: dict[str, dict[str, float]] = {
    "rolled": {"amplitude_deg": 60.0, "period_frames": 120.0},
    "blurred": {"streak_frames": 2.0},
    "walkers": {"frames_per_walker": 150.0, "seed": 0.0},
}
"""Stress -> its settings. ``rolled``: every frame turned by ``roll_schedule`` (+-60 degrees, a swing every 120
frames, up to 3.1 degrees a frame). ``blurred``: every colour image smeared by ``motion_blurred_sequence`` along the
camera's motion over 2 frames of the recording (every 2nd frame of it: a camera twice as fast whose shutter is open
for the whole frame interval; every 5th: five times as fast, open for 40% of it). ``walkers``: people and crates
(``walkers_sequence``) walking across the view one after another, one for every 150 frames of the recording (at
least one), between the camera and most of the scene."""

STRESSED: dict[str, tuple[str, str]] = {f"{name}-{stress}": (name, stress) for stress in STRESSES for name in REAL}
"""Stressed dataset name -> (the real one it is made from, the stress); written into OUT/data/<name> with the colour
registered to depth first; runs at full rate and subsampled like the real sets, its ratio taken to the real set."""

SYNTHETIC: dict[str, SyntheticConfig] = {
    "synthetic": SYNTHETIC_CONFIG,
    "synthetic-moving": replace(SYNTHETIC_CONFIG, moving_objects=2),
    "synthetic-crowd": replace(SYNTHETIC_CONFIG, moving_objects=6),
    "synthetic-fast-rotation": replace(SYNTHETIC_CONFIG, pan_deg_per_frame=3.0),
}
"""Synthetic dataset name -> its render (into OUT/data/<name>); full rate only. ``synthetic-moving``: a person and
a box walk across the view (4% of the pixels where they are in view, 10% at most); ``synthetic-crowd``: three
people and three boxes, one after another, always one or more in view (13% of the pixels, 18% at most);
``synthetic-fast-rotation``: the view pans 3 deg per frame more (3.8-4.5 deg between frames in all, against
0.7-1.5)."""

BASELINE = {
    "synthetic-moving": "synthetic",
    "synthetic-crowd": "synthetic",
    "synthetic-fast-rotation": "synthetic",
    **{name: real for name, (real, _) in STRESSED.items()},
}
"""Dataset -> the dataset whose full-rate ATE its ratio is taken to (default: itself)."""

DATASETS = [*REAL, *STRESSED, *SYNTHETIC]
QUICK_SKIP = tuple(name for name in [*REAL, *STRESSED] if name.startswith("7scenes-redkitchen"))
DEFAULT_STEPS = (5, 10, 20)
MIN_FRAMES = 3
"""A subsampling that leaves fewer frames than this is skipped."""
FLAG_RATIO = 3.0
"""A subsampled run whose ATE exceeds this many times its full-rate ATE should be flagged by the trust verdict."""
GT_REFERENCE = "gt_poses_mesh"
STATIC_OBSERVED = "static_observed"
STATIC_SURFACE = "static_surface"


@dataclass(frozen=True)
class Planned:
    """One planned run: ``frames`` is what remains after taking every ``step``-th frame; a non-empty ``skip``
    says why it does not run."""

    dataset: str
    step: int
    frames: int
    skip: str = ""


@dataclass
class Row:
    """One run's results (what the table shows)."""

    dataset: str
    step: int
    variant: str
    overrides: list[str]
    frames: int
    status: str = "ok"
    """``ok``, ``failed`` or ``skipped``."""
    error: str = ""
    wall_s: float | None = None
    peak_rss_mb: float | None = None
    stage_wall_s: dict[str, float] = field(default_factory=dict)
    stage_status: dict[str, str] = field(default_factory=dict)
    ate_cm: float | None = None
    """SE(3) ATE RMSE after a rigid alignment (``recon.evaluate.ate``) over the frames in trajectory.tum."""
    ate_matched: int | None = None
    ate_ratio: float | None = None
    """ate_cm over the full-rate ATE of ``baseline`` (same variant)."""
    full_same_frames_cm: float | None = None
    """A subsampled run: the ATE of the full-rate run (same variant) over this run's frames only (a like-for-like
    baseline: ATE over 5 frames and over 50 of one trajectory differ by their alignment alone)."""
    baseline: str = ""
    summary: dict[str, Any] = field(default_factory=dict)
    mesh: dict[str, dict[str, float]] = field(default_factory=dict)
    """Reference name -> accuracy / completeness / precision / recall / F-score at MESH_THRESHOLD_M."""
    trust: dict[str, Any] = field(default_factory=dict)
    trust_source: str = ""
    """``report.json`` (its own trust section) or ``assess_trust`` (computed here from the report)."""
    git_head: str = ""


def plan_runs(frame_counts: dict[str, int], steps: tuple[int, ...], subsampled: set[str]) -> list[Planned]:
    """Every (dataset, step) to run, in order: full rate first, then each of ``steps`` for the datasets in
    ``subsampled``; a step that leaves fewer than MIN_FRAMES frames is planned as skipped with the reason."""
    plan = []
    for dataset, n in frame_counts.items():
        for step in [1, *(s for s in steps if s != 1)] if dataset in subsampled else [1]:
            kept = len(range(0, n, step))
            skip = f"{n} frames at step {step} leave {kept} (fewer than {MIN_FRAMES})" if kept < MIN_FRAMES else ""
            plan.append(Planned(dataset, step, kept, skip))
    return plan


def set_ratios(rows: list[Row]) -> None:
    """Each finished row's ATE over its baseline's full-rate ATE (same variant); None where either is missing."""
    full = {(r.dataset, r.variant): r.ate_cm for r in rows if r.step == 1 and r.status == "ok"}
    for r in rows:
        r.baseline = BASELINE.get(r.dataset, r.dataset)
        base = full.get((r.baseline, r.variant))
        r.ate_ratio = r.ate_cm / base if r.ate_cm is not None and base else None


def trust_findings(rows: list[Row]) -> dict[str, list[str]]:
    """How the trust verdict matches the ATE, row labels per finding.

    ``missed``: subsampled or stressed runs whose ATE exceeds FLAG_RATIO x full rate, not flagged; ``caught``:
    those flagged; ``false_alarms``: full-rate runs flagged; ``flagged_ok``: subsampled or stressed runs flagged
    whose ATE ratio is within FLAG_RATIO (or unknown); ``silent_full_rate``: full-rate runs not flagged;
    ``errored``: runs that ended with an error (``recon run`` exit status not 0: loud, not silent, but no ATE).
    """
    kinds = ("missed", "caught", "false_alarms", "flagged_ok", "silent_full_rate", "errored")
    out: dict[str, list[str]] = {k: [] for k in kinds}
    for r in rows:
        if r.status == "failed":
            out["errored"].append(row_label(r))
        if r.status != "ok" or not r.trust:
            continue
        flagged, label = not r.trust.get("trusted", True), row_label(r)
        if r.step == 1 and r.baseline == r.dataset:
            out["false_alarms" if flagged else "silent_full_rate"].append(label)
        elif r.ate_ratio is not None and r.ate_ratio > FLAG_RATIO:
            out["caught" if flagged else "missed"].append(label)
        elif flagged:
            out["flagged_ok"].append(label)
    return out


def row_label(r: Row) -> str:
    return f"{r.dataset} step {r.step}" + ("" if r.variant == "default" else f" ({r.variant})")


# --------------------------------------------------------------------------------------------------------------
# Running


def _sequence_folder(dataset: str, data: Path, out: Path) -> Path:
    """The dataset's sequence folder; a synthetic or stressed one is written first unless already there as asked."""
    if dataset in REAL:
        return (data / REAL[dataset]).resolve()
    folder = out / "data" / dataset.replace("/", "__")
    if dataset in STRESSED:
        real, stress = STRESSED[dataset]
        source = (data / REAL[real]).resolve()
        made = {"source": str(source), **STRESSES[stress]}
        return _written(folder, f"{stress}.json", made, lambda: _write_stressed(source, folder, stress))
    config = SYNTHETIC[dataset]
    return _written(folder, "synthetic_config.json", asdict(config), lambda: write_synthetic(folder, config))


def _written(folder: Path, stamp_name: str, made: dict[str, Any], write: Callable[[], object]) -> Path:
    """``folder``, written by ``write()`` unless its stamp file already records ``made`` (then kept as it is)."""
    stamp = folder / stamp_name
    wanted = json.dumps(made, default=str, sort_keys=True)
    if not stamp.is_file() or stamp.read_text() != wanted:
        if folder.exists():
            shutil.rmtree(folder)
        write()
        atomic_write_text(stamp, wanted)
    return folder


def _write_stressed(source: Path, folder: Path, stress: str) -> None:
    """``source`` with its colour registered to depth as ``recon run`` would, every frame stressed (``STRESSES``),
    as a TUM folder."""
    sequence, _ = apply_color_registration(open_sequence(source), InputConfig())
    settings = STRESSES[stress]
    if stress == "rolled":
        stressed = rolled_sequence(sequence, roll_schedule(len(sequence), **settings))
    elif stress == "walkers":
        count = max(1, round(len(sequence) / settings["frames_per_walker"]))
        stressed = walkers_sequence(sequence, count=count, seed=int(settings["seed"]))
    else:
        stressed = motion_blurred_sequence(sequence, **settings)
    convert_sequence(stressed, folder, "tum")


def _references(dataset: str, sequence: Path, out: Path, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    """Mesh reference points (world frame of the ground truth, metres) by name.

    Synthetic: the static surface the camera saw (every 4th pixel of every frame of the same camera path rendered
    without moving objects) and 200,000 samples of the whole static surface (surface.ply). Real: the vertices of
    the mesh fused at the ground-truth poses (gt_poses.py, every frame), or none where that failed; a stressed copy
    takes its recording's (``sequence`` is then that recording's folder): the walkers' ghosts are no surface.
    """
    if dataset in SYNTHETIC:
        static = replace(SYNTHETIC[dataset], moving_objects=0)
        surface = read_mesh(sequence / "surface.ply")
        return {
            STATIC_OBSERVED: render_sequence(static).observed_points(stride=4),
            STATIC_SURFACE: sample_surface((surface.vertices, surface.triangles), SURFACE_SAMPLES, seed=0),
        }
    run_dir = out / "runs" / dataset.replace("/", "__") / "gt-poses"
    if not (run_dir / "mesh.ply").is_file():
        run_dir.parent.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, str(RECONSTRUCT / "gt_poses.py"), str(sequence), "--out", str(run_dir)]
        code, wall, _ = run_child(cmd, run_dir.parent / "gt-poses.log")
        meta.setdefault("gt_poses", {})[dataset] = {"exit": code, "wall_s": wall}
    if not (run_dir / "mesh.ply").is_file():
        print(f"    no {GT_REFERENCE} for {dataset}: no mesh metrics", flush=True)
        return {}
    return {GT_REFERENCE: read_mesh(run_dir / "mesh.ply").vertices}


def _metrics(row: Row, sequence: Path, run_dir: Path, references: dict[str, np.ndarray]) -> None:
    """ATE (SE(3)) of trajectory.tum, and the mesh against each reference after the view alignment
    (``recon.evaluate.view_alignment``: camera centres and the space in front of them, so orientation counts;
    on a few-frame trajectory the ATE's centre-only alignment leaves the rotation undetermined)."""
    gt = open_sequence(sequence).ground_truth
    est = read_trajectory(run_dir / "trajectory.tum")
    result = ate(gt, est)
    row.ate_cm, row.ate_matched = 100.0 * result.rmse, result.matched
    align = view_alignment(gt, est)
    vertices = read_mesh(run_dir / "mesh.ply").vertices @ align[:3, :3].T + align[:3, 3]
    for name, ref in references.items():
        row.mesh[name] = mesh_accuracy_completeness(vertices, ref, MESH_THRESHOLD_M)


def run_one(plan: Planned, sequence: Path, variant: str, overrides: list[str], out: Path, refs: dict) -> Row:
    """One ``recon run`` of ``plan`` into ``out/runs/<dataset>/<variant>-step<N>``, with its metrics."""
    row = Row(plan.dataset, plan.step, variant, list(overrides), plan.frames)
    if plan.skip:
        row.status, row.error = "skipped", plan.skip
        return row
    run_dir = out / "runs" / plan.dataset.replace("/", "__") / f"{variant}-step{plan.step}"
    sets = ([f"input.step={plan.step}"] if plan.step != 1 else []) + list(overrides)
    cmd = [sys.executable, "-m", "recon.cli", "run", str(sequence), "--out", str(run_dir)]
    for item in sets:
        cmd += ["--set", item]
    if run_dir.exists():
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    row.git_head = git_head()
    code, row.wall_s, row.peak_rss_mb = run_child(cmd, run_dir.parent / f"{run_dir.name}.log")
    report_path = run_dir / "report.json"
    if code != 0 or not report_path.is_file() or not (run_dir / "trajectory.tum").is_file():
        row.status, row.error = "failed", f"exit {code}; see {run_dir.name}.log"
        return row
    report = json.loads(report_path.read_text())
    row.summary = report.get("summary", {})
    stages = report["invocation"].get("stages", {})
    row.stage_wall_s = {k: float(v.get("wall_s") or 0.0) for k, v in stages.items()}
    row.stage_status = {k: str(v.get("status")) for k, v in stages.items()}
    row.trust, row.trust_source = (
        (report["trust"], "report.json") if "trust" in report else (assess_trust(report), "assess_trust")
    )
    try:
        _metrics(row, sequence, run_dir, refs)
        if plan.step != 1:
            full_dir = run_dir.with_name(f"{variant}-step1")
            row.full_same_frames_cm = _full_rate_on_these_frames(sequence, run_dir, full_dir)
    except (OSError, ValueError) as exc:
        row.error = f"metrics: {exc}"
    return row


def _full_rate_on_these_frames(sequence: Path, run_dir: Path, full_dir: Path) -> float | None:
    """ATE (cm) of the full-rate run's trajectory over the frames of ``run_dir``'s (None without a full-rate run)."""
    if not (full_dir / "trajectory.tum").is_file():
        return None
    own, full = read_trajectory(run_dir / "trajectory.tum"), read_trajectory(full_dir / "trajectory.tum")
    keep = np.isin(np.round(full.timestamps, 6), np.round(own.timestamps, 6))
    if keep.sum() < 3:
        return None
    return 100.0 * ate(open_sequence(sequence).ground_truth, Trajectory(full.timestamps[keep], full.poses[keep])).rmse


# --------------------------------------------------------------------------------------------------------------
# Tables


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def _mesh_cells(r: Row) -> list[str]:
    """reference, P, R, F (observed static surface or gt-poses mesh), and P against the whole static surface."""
    name = STATIC_OBSERVED if STATIC_OBSERVED in r.mesh else GT_REFERENCE if GT_REFERENCE in r.mesh else None
    m = r.mesh.get(name, {}) if name else {}
    whole = r.mesh.get(STATIC_SURFACE, {}).get("precision")
    return [name or "-", *(_fmt(m.get(k), ".3f") for k in ("precision", "recall", "fscore")), _fmt(whole, ".3f")]


def format_markdown(rows: list[Row], meta: dict[str, Any]) -> str:
    """results.md: the header (date, CPU, command), one table of every row, and the trust findings."""
    overrides = " ".join(f"--set {s}" for s in meta.get("overrides", [])) or "none (the default configuration)"
    lines = [
        "# Robustness benchmark",
        "",
        f"Started {meta.get('started')}, {meta.get('cpus')} CPUs; code {meta.get('git_head')}.",
        meta.get("cpu_line", "CPU: not recorded"),
        f"Command: `{meta.get('command')}`; variant `{meta.get('variant')}`, overrides: {overrides}.",
        f"ATE: SE(3), cm, over the run's own frames; x full: over the full-rate ATE of the same (or, for the synthetic "
        "variants, the static) room; full here: the full-rate run's ATE over this run's frames only, and x here: ATE "
        f"over it. Mesh at {MESH_THRESHOLD_M * 100:.0f} cm after the view alignment; "
        "P whole: precision against the whole static surface (ghosts lower it).",
        "",
    ]
    head = ["dataset", "step", "frames", "ATE cm", "x full", "full here", "x here", "main segment", "keyframes"]
    head += ["bridged", "segments"]
    head += ["mesh ref", "P", "R", "F", "P whole", "train s", "wall s", "trusted", "reasons"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r.status != "ok":
            lines.append(f"| {r.dataset} | {r.step} | {r.frames} | {r.status}: {r.error} |" + " |" * (len(head) - 4))
            continue
        s = r.summary
        cells = [
            r.dataset,
            str(r.step),
            str(r.frames),
            _fmt(r.ate_cm),
            _fmt(r.ate_ratio),
            _fmt(r.full_same_frames_cm),
            _fmt(r.ate_cm / r.full_same_frames_cm if r.ate_cm is not None and r.full_same_frames_cm else None),
            str(s.get("frames_reconstructed", "-")),
        ]
        cells += [str(s.get("keyframes", "-")), str(s.get("edges_bridge", "-")), str(s.get("segments", "-"))]
        train = "skip" if r.stage_status.get("train") == "skipped" else _fmt(r.stage_wall_s.get("train"), ".1f")
        cells += [*_mesh_cells(r), train, _fmt(r.wall_s, ".1f")]
        cells += ["yes" if r.trust.get("trusted") else "**no**", "; ".join(r.trust.get("reasons", [])) or "-"]
        lines.append("| " + " | ".join(cells) + " |")
    findings = trust_findings(rows)
    lines += [
        "",
        f"## Trust verdict against the ATE (flag expected where ATE > {FLAG_RATIO:g}x full rate)",
        "",
        f"- subsampled runs over {FLAG_RATIO:g}x, flagged: {', '.join(findings['caught']) or 'none'}",
        f"- subsampled runs over {FLAG_RATIO:g}x, NOT flagged: {', '.join(findings['missed']) or 'none'}",
        f"- full-rate runs flagged: {', '.join(findings['false_alarms']) or 'none'}",
        f"- full-rate runs silent: {', '.join(findings['silent_full_rate']) or 'none'}",
        f"- other flagged runs (ratio within {FLAG_RATIO:g}x or unknown): "
        f"{', '.join(findings['flagged_ok']) or 'none'}",
        f"- runs that ended with an error (loud, no ATE): {', '.join(findings['errored']) or 'none'}",
        "",
    ]
    return "\n".join(lines)


def write_results(out: Path, rows: list[Row], meta: dict[str, Any]) -> None:
    """(Re)write results.json and results.md."""
    set_ratios(rows)
    data = {"meta": meta, "rows": [asdict(r) for r in rows], "trust_findings": trust_findings(rows)}
    atomic_write_text(out / "results.json", json.dumps(data, indent=2, default=float) + "\n")
    atomic_write_text(out / "results.md", format_markdown(rows, meta) + "\n")


# --------------------------------------------------------------------------------------------------------------
# Command line


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for run dirs, results.json, results.md")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help=f"data root (default {DEFAULT_DATA})")
    parser.add_argument("--datasets", default="", help=f"comma list of: {', '.join(DATASETS)} (default all)")
    parser.add_argument("--quick", action="store_true", help=f"leave out {', '.join(QUICK_SKIP)}")
    parser.add_argument(
        "--steps",
        default=",".join(map(str, DEFAULT_STEPS)),
        help="subsampling steps of the real sets (default 5,10,20)",
    )
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="passed to every recon run"
    )
    parser.add_argument(
        "--variant", default="", help="name of the configuration in the tables (required with --set; else 'default')"
    )
    parser.add_argument("--tables-only", action="store_true", help="rewrite results.md from OUT/results.json")
    args = parser.parse_args(argv)
    if args.overrides and args.variant in ("", "default"):
        parser.error("--set needs --variant NAME (the tables say which configuration each number is from)")
    args.variant = args.variant or "default"
    try:
        args.steps = tuple(int(s) for s in args.steps.split(",") if s.strip())
    except ValueError:
        parser.error(f"--steps must be a comma list of integers, got {args.steps!r}")
    if any(s < 1 for s in args.steps):
        parser.error("--steps must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the plan; exit 1 when any run failed, 130 when interrupted (the finished rows are written)."""
    args = parse_args(argv)
    out: Path = args.out.resolve()
    if args.tables_only:
        data = json.loads((out / "results.json").read_text())
        write_results(out, [Row(**r) for r in data["rows"]], data["meta"])
        return 0
    cpu = precision_report(ModelConfig.precision)
    print(cpu_summary(cpu), flush=True)
    datasets = select(args.datasets, [d for d in DATASETS if not (args.quick and d in QUICK_SKIP)], "datasets")
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "cpu_line": cpu_summary(cpu),
        "cpus": os.cpu_count(),
        "command": " ".join(["python pipelines/robustness/run.py", *(argv if argv is not None else sys.argv[1:])]),
        "variant": args.variant,
        "overrides": args.overrides,
        "steps": list(args.steps),
        "git_head": git_head(),
        "load_average_start": os.getloadavg(),
        "synthetic": {d: asdict(SYNTHETIC[d]) for d in datasets if d in SYNTHETIC},
        "stressed": {d: {"source": STRESSED[d][0], **STRESSES[STRESSED[d][1]]} for d in datasets if d in STRESSED},
    }
    folders = {d: _sequence_folder(d, args.data, out) for d in datasets}
    plan = plan_runs({d: len(open_sequence(folders[d])) for d in datasets}, args.steps, {*REAL, *STRESSED})
    rows: list[Row] = []
    references: dict[str, dict[str, np.ndarray]] = {}
    try:
        for item in plan:
            print(
                f"[{time.strftime('%H:%M:%S')}] {item.dataset} step {item.step} ({item.frames} frames, load "
                f"{os.getloadavg()[0]:.1f}) ...",
                flush=True,
            )
            if not item.skip and item.dataset not in references:
                real = STRESSED[item.dataset][0] if item.dataset in STRESSED else item.dataset
                references[item.dataset] = _references(real, _sequence_folder(real, args.data, out), out, meta)
            row = run_one(
                item, folders[item.dataset], args.variant, args.overrides, out, references.get(item.dataset, {})
            )
            rows.append(row)
            write_results(out, rows, meta)
            verdict = "-" if not row.trust else "trusted" if row.trust["trusted"] else "FLAGGED"
            print(
                f"    {row.status} {_fmt(row.wall_s, '.1f')} s, ATE {_fmt(row.ate_cm)} cm (x{_fmt(row.ate_ratio)}), "
                f"{verdict} {row.error}",
                flush=True,
            )
    except KeyboardInterrupt:
        meta["interrupted"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
        write_results(out, rows, meta)
        print(f"interrupted: {len(rows)} rows kept in {out / 'results.json'}", file=sys.stderr)
        return 130
    meta["load_average_end"] = os.getloadavg()
    write_results(out, rows, meta)
    failed = [r for r in rows if r.status == "failed"]
    for r in failed:
        print(f"FAILED {row_label(r)}: {r.error}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
