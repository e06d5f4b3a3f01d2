"""Pairwise registration benchmark: the paper's Table 1 metrics, its inference ablations and Table 3.

Pairs 20 frames apart on SUN3D study room fragment-2 and on 7-Scenes RedKitchen frames 800-999
(held out: the shipped model trains on frames 0-799). Every method runs in this one process, so the
median milliseconds per pair are comparable. Glue only: methods come from ``recon.pairwise`` by name.

    python pipelines/pairwise/run.py --out runs/pairwise

writes ``results.json`` (every row's options, summary and per-pair records) and ``results.md``.
A row whose method cannot be built (e.g. ``learned`` missing, or an option it does not take) is
reported in both files and on stderr, and the exit status is 1 unless ``--allow-missing``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import recon
from recon.config import InputConfig, ModelConfig
from recon.errors import ReconError
from recon.io.formats.atomic import atomic_write_text
from recon.model.precision import cpu_info, cpu_summary, precision_report
from recon.pairwise import make_method
from recon.pairwise.evaluation import PairsEvaluation, evaluate_pairs, format_summary_table
from recon.stages.prepare import apply_color_registration
from recon.synthetic import motion_blurred_sequence

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ROOT.parent / "shared" / "data"

DATASETS: list[tuple[str, str, range | None]] = [
    ("sun3d-studyroom fragment-2", "sun3d-studyroom/fragment-2-rgbd-frames", None),
    ("7-Scenes redkitchen 800-999", "7scenes-redkitchen", range(800, 1000)),
]
"""(label, folder under the data root, frames to use or None for all)."""

Row = tuple[str, str, dict[str, Any]]
"""(label in the tables, method name, options for ``make_method``)."""

BASELINE_ROWS: list[Row] = [
    ("identity", "identity", {}),
    ("sift", "sift", {}),
    ("sift-refit", "sift-refit", {}),
    ("orb", "orb", {}),
    ("fpfh", "fpfh", {}),
    ("odometry-p2p", "odometry-p2p", {}),
    ("odometry-hybrid", "odometry-hybrid", {}),
]

PAPER_SUBSETS: dict[str, Any] = {"estimator_test": "subsets"}
"""The paper's test-time pose search (its randomized subsets) in place of the default RANSAC."""

# The learned rows: options of recon.pairwise.learned.make_learned (``checkpoint``, ``random_init``, and
# the inference fields of recon.config.ModelConfig). A name it does not take is reported, never dropped.
LEARNED_ROWS: list[Row] = [
    ("learned (shipped)", "learned", {}),
    ("learned (untrained)", "learned", {"random_init": True}),
    # The paper's inference as written: the best random subset's fit (our default: RANSAC), no inlier refit.
    ("learned (shipped): paper's subsets", "learned", PAPER_SUBSETS),
    ("learned (shipped): paper's subsets, no inlier refit", "learned", {**PAPER_SUBSETS, "refit_threshold_test": 0.0}),
    (
        "learned (untrained): paper's subsets, no inlier refit",
        "learned",
        {"random_init": True, **PAPER_SUBSETS, "refit_threshold_test": 0.0},
    ),
    ("learned: no ratio test (inference)", "learned", {"ratio_test_test": False}),
    ("learned: no randomized optimisation (inference)", "learned", {**PAPER_SUBSETS, "randomized_test": False}),
    # The accuracy cost of the coarse-to-fine speed-up: the same weights with exact dense matching.
    ("learned: exact matching (inference)", "learned", {"matching_test": "full"}),
]

HARD_SETS: list[tuple[str, str, range | None, tuple[int, ...], int]] = [
    ("7-Scenes redkitchen 800-999", "7scenes-redkitchen", range(800, 1000), (20, 40, 60), 5),
    ("sun3d-studyroom fragment-2", "sun3d-studyroom/fragment-2-rgbd-frames", None, (20, 40), 1),
]
"""``--hard``: (label, folder, frames, gaps, stride between pairs). SUN3D fragment-2 has 50 frames: no gap 60."""

HARD_ROLL_DEG = 60.0
"""``--hard``: each set again with frame b rolled in-plane by a seeded angle in [-60, 60] degrees."""

HARD_ROWS: list[Row] = [
    *BASELINE_ROWS,
    LEARNED_ROWS[0],
    LEARNED_ROWS[1],
    ("learned (shipped): no roll search", "learned", {"roll_search_test": []}),
    LEARNED_ROWS[2],
    ("learned (untrained): paper's subsets", "learned", {"random_init": True, **PAPER_SUBSETS}),
    *([("learned (shipped): float32", "learned", {"precision": "float32"})] if cpu_info().native_bf16 else []),
]
"""``--hard``: every registry method, the shipped and the untrained network (by default with the roll search where a
pose's confidence is below ``model.roll_search_below``), the shipped one without the search, both with the paper's
subsets in place of RANSAC, and on a CPU with native bf16 (where the defaults compute in bfloat16) the shipped one in
float32 (``--checkpoint``: one row more)."""

SUBSETS = (5, 10, 20, 50, 100, 200)
"""Paper Table 3: the number of random correspondence subsets at inference (80 correspondences each)."""


def subset_rows(subsets: tuple[int, ...] = SUBSETS) -> list[Row]:
    return [(f"learned: {n} subsets", "learned", {**PAPER_SUBSETS, "subsets_test": n}) for n in subsets]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for results.json and results.md")
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help=f"data root (default {DEFAULT_DATA})")
    parser.add_argument("--gap", type=int, default=20, help="frames between the two views of a pair")
    parser.add_argument("--stride", type=int, default=1, help="step between first frames of pairs")
    parser.add_argument("--max-pairs", type=int, default=None, help="at most this many pairs per dataset")
    parser.add_argument("--dataset", default="", help="run only datasets whose label contains this text")
    parser.add_argument("--only", default="", help="comma-separated row labels or method names to run")
    parser.add_argument("--no-learned", action="store_true", help="run the baselines only")
    parser.add_argument("--checkpoint", type=Path, default=None, help="checkpoint option for the trained rows")
    parser.add_argument("--allow-missing", action="store_true", help="exit 0 even if some rows could not run")
    parser.add_argument(
        "--hard", action="store_true", help="the hard pairs: gaps 20 / 40 / 60, each also rolled (HARD_SETS)"
    )
    parser.add_argument(
        "--blur",
        type=float,
        default=0.0,
        help="motion-blur every frame along its camera's motion over this many frames (recon.synthetic)",
    )
    parser.add_argument(
        "--color-registration", default="auto", help="as recon run's input.color_registration (auto, off, numbers)"
    )
    return parser.parse_args(argv)


def selected_rows(args: argparse.Namespace) -> list[Row]:
    rows = list(BASELINE_ROWS)
    if args.hard:
        rows = list(HARD_ROWS)
        if args.checkpoint is not None:
            rows.append(("learned (checkpoint)", "learned", {"checkpoint": str(args.checkpoint)}))
    elif not args.no_learned:
        learned = LEARNED_ROWS + subset_rows()
        if args.checkpoint is not None:  # every row but the untrained one loads the checkpoint
            learned = [(label, name, _with_checkpoint(opts, args.checkpoint)) for label, name, opts in learned]
        rows += learned
    if args.only:
        wanted = {w.strip() for w in args.only.split(",") if w.strip()}
        rows = [row for row in rows if row[0] in wanted or row[1] in wanted]
    return rows


def _with_checkpoint(options: dict[str, Any], checkpoint: Path) -> dict[str, Any]:
    return options if options.get("random_init") else {**options, "checkpoint": str(checkpoint)}


def run_dataset(
    label: str,
    path: Path,
    frames: range | None,
    rows: list[Row],
    args: argparse.Namespace,
    plan: tuple[int, int, float] | None = None,
) -> dict[str, Any]:
    """Evaluate every row on one dataset; rows that cannot be built land in ``not_run`` with the reason.

    plan: (gap, stride, roll in degrees) of the pairs; None: ``args.gap``, ``args.stride``, no roll.
    """
    gap, stride, roll = plan if plan is not None else (args.gap, args.stride, 0.0)
    sequence, registration = apply_color_registration(
        recon.open_sequence(path), InputConfig(color_registration=args.color_registration)
    )
    if args.blur > 0:  # along the full-rate motion, before any selection
        sequence = motion_blurred_sequence(sequence, streak_frames=args.blur)
    if frames is not None:
        sequence = sequence.select(frames)
    results: dict[str, Any] = {
        "path": str(path),
        "frames": _frames_text(frames, len(sequence)),
        "gap": gap,
        "stride": stride,
        "roll_deg": roll,
        "blur_streak_frames": args.blur,
        "color_registration": registration,
        "rows": {},
    }
    not_run: dict[str, str] = {}
    for row_label, name, options in rows:
        try:
            method = make_method(name, **options)
        except ReconError as exc:
            not_run[row_label] = str(exc)
            print(f"[{label}] NOT RUN {row_label}: {exc}", file=sys.stderr)
            continue
        start = time.perf_counter()
        evaluation = evaluate_pairs(sequence, method, gap, stride, args.max_pairs, _progress(row_label), roll_deg=roll)
        print(f"[{label}] {row_label}: {_one_line(evaluation)} ({time.perf_counter() - start:.0f} s)", flush=True)
        results["rows"][row_label] = {"method": name, "options": options, **evaluation.as_dict()}
    results["not_run"] = not_run
    return results


def _plans(args: argparse.Namespace) -> list[tuple[str, str, range | None, tuple[int, int, float] | None]]:
    """(label, folder, frames, (gap, stride, roll) or None for the command line's) of every set to run."""
    blurred = f", blurred over {args.blur:g} frames" if args.blur > 0 else ""
    if not args.hard:
        return [(f"{label}{blurred}", folder, frames, None) for label, folder, frames in DATASETS]
    rolled = f", rolled +-{HARD_ROLL_DEG:.0f} deg"
    return [
        (f"{label}, gap {gap}{rolled if roll else ''}{blurred}", folder, frames, (gap, stride, roll))
        for label, folder, frames, gaps, stride in HARD_SETS
        for gap in gaps
        for roll in (0.0, HARD_ROLL_DEG)
    ]


def _frames_text(frames: range | None, count: int) -> str:
    return f"{frames.start}-{frames.stop - 1}" if frames is not None else f"all {count}"


def _progress(label: str) -> Any:
    def report(done: int, total: int) -> None:
        print(f"\r  {label}: {done}/{total}", end="\n" if done == total else "", file=sys.stderr, flush=True)

    return report


def _one_line(evaluation: PairsEvaluation) -> str:
    s = evaluation.summary
    return (
        f"R@5 {s['rot_acc_5']:.1f}  t@5 {s['trans_acc_5']:.1f}  t@10 {s['trans_acc_10']:.1f}  "
        f"C@1 {s['chamfer_acc_1']:.1f}  failed {s['failed']:.0f}/{s['pairs']:.0f}  {s['ms_median']:.0f} ms"
    )


def markdown(report: dict[str, Any]) -> str:
    """Per dataset: the methods table (Table 1 metrics and ablations) and the subsets table (Table 3)."""
    parts = [
        "# Pairwise registration benchmark\n\n",
        f"Pairs {report['gap']} frames apart (stride {report['stride']}) unless a set says otherwise; accuracies in "
        "%, rotation in deg, "
        "translation and chamfer in cm, median ms per pair, all in one run on "
        f"{report['machine']}. A failed pair counts as wrong in every accuracy.\n\n",
        f"{cpu_summary(report['cpu'])}\n\n",
    ]
    subset_labels = {label for label, _, _ in subset_rows()}
    for label, dataset in report["datasets"].items():
        rows = {name: row["summary"] for name, row in dataset["rows"].items()}
        main = {k: v for k, v in rows.items() if k not in subset_labels}
        subsets = {k: v for k, v in rows.items() if k in subset_labels}
        parts.append(f"## {label} (frames {dataset['frames']})\n\n")
        parts.append(format_summary_table(main))
        if subsets:
            parts.append(f"\n### {label}: random subsets at inference (paper Table 3)\n\n")
            parts.append(format_summary_table(subsets))
        if dataset["not_run"]:
            parts.append("\nNot run:\n\n")
            parts.extend(f"- {name}: {reason}\n" for name, reason in dataset["not_run"].items())
        parts.append("\n")
    return "".join(parts)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    rows = selected_rows(args)
    report: dict[str, Any] = {
        "gap": args.gap,
        "stride": args.stride,
        "max_pairs": args.max_pairs,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "cpu": precision_report(ModelConfig.precision),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "datasets": {},
    }
    print(cpu_summary(report["cpu"]), flush=True)
    try:
        for label, folder, frames, plan in _plans(args):
            if args.dataset.lower() not in label.lower():
                continue
            report["datasets"][label] = run_dataset(label, args.data / folder, frames, rows, args, plan)
    except ReconError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "results.json", json.dumps(report, indent=1, default=float) + "\n")
    atomic_write_text(args.out / "results.md", markdown(report))
    print(f"wrote {args.out / 'results.json'} and {args.out / 'results.md'}")
    missing = sum(len(d["not_run"]) for d in report["datasets"].values())
    if missing and not args.allow_missing:
        print(f"{missing} row(s) could not run (see results.md); --allow-missing to accept", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
