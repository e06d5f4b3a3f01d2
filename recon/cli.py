"""The ``recon`` command line: argument parsing, progress display, error -> exit code; nothing else."""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import logging
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import MofNCompleteColumn, Progress
from rich.table import Table

from recon.errors import ReconError
from recon.logs import Terminal, capture_native_output, configure_logging

console = Console()
err_console = Console(stderr=True)
logger = logging.getLogger(__name__)

Command = Callable[[argparse.Namespace], int]

# Rich's live display would take over sys.stdout / sys.stderr, and Open3D's lines (printed through Python's
# print) would reach the terminal past recon.logs' capture of file descriptors 1 and 2.
_NO_REDIRECT = {"redirect_stdout": False, "redirect_stderr": False}


def main(argv: Sequence[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    if not hasattr(args, "func"):
        parser.print_help()
        return 1
    # Open3D's C++ log lines are taken off the console (into the run's recon.log); see recon.logs.
    with capture_native_output() as terminal, _on_terminal(terminal):
        try:
            return int(args.func(args) or 0)
        except ReconError as exc:
            err_console.print(f"[red]error:[/red] {exc}", highlight=False, soft_wrap=True)
            return exc.exit_code
        except KeyboardInterrupt:
            err_console.print("interrupted")
            return 130


@contextlib.contextmanager
def _on_terminal(terminal: Terminal) -> Iterator[None]:
    """Point the rich consoles at the real terminal while file descriptors 1 and 2 are captured, so that
    progress bars still see a terminal; where the output is not a terminal they keep Python's streams."""
    moved = []
    for rich_console, stream in ((console, terminal.stdout), (err_console, terminal.stderr)):
        if stream is not None and stream.isatty():
            rich_console.file = stream
            moved.append(rich_console)
    try:
        yield
    finally:
        for rich_console in moved:
            rich_console.file = None  # type: ignore[assignment]  # rich: back to sys.stdout / sys.stderr


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="recon", description="Offline RGB-D reconstruction (UnsupervisedR&R).")
    parser.add_argument(
        "-v", "--verbose", action="store_true", help="debug logging, and every library's log lines on the console"
    )
    sub = parser.add_subparsers(metavar="COMMAND")

    p = sub.add_parser("run", help="reconstruct a sequence: trajectory, mesh and report into a run directory")
    p.add_argument("sequence", type=Path)
    p.add_argument("--out", type=Path, default=None, help="run directory (default: runs/<sequence name>)")
    p.add_argument("--force", default=None, metavar="STAGE", help="rerun from this stage even if cached")
    _add_config_options(p)
    _add_input_options(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("batch", help="run the pipeline on many sequences on Dask (local cluster by default)")
    p.add_argument("spec", help="a YAML spec listing sequences, or a glob of sequence paths")
    p.add_argument("--out", type=Path, required=True, help="one run directory per sequence, plus the summaries")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="an existing Dask scheduler")
    p.add_argument("--workers", type=int, default=None, help="local cluster workers (default: sized to the cores)")
    p.add_argument("--threads", type=int, default=None, help="compute threads per worker (default 1)")
    p.add_argument("--retries", type=int, default=1, help="extra attempts for a failed sequence")
    p.set_defaults(func=_cmd_batch)

    p = sub.add_parser("info", help="describe a sequence: format, frames, intrinsics, depth, ground truth")
    p.add_argument("path", type=Path)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    _add_input_options(p)
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("eval", help="ATE / RPE of an estimated trajectory against ground truth")
    p.add_argument("gt", type=Path, help="ground-truth trajectory (.tum/.txt, .kitti, .log)")
    p.add_argument("est", type=Path, help="estimated trajectory")
    p.add_argument("--max-dt", type=float, default=0.02, help="timestamp association tolerance, s")
    p.add_argument("--no-align", action="store_true", help="compare without SE(3) alignment")
    p.add_argument("--delta", type=float, default=1.0, help="RPE step")
    p.add_argument("--delta-unit", choices=("frames", "seconds"), default="frames")
    p.add_argument(
        "--sequence",
        type=Path,
        default=None,
        help="the recording: also report which scale of each trajectory's translations its depth agrees with",
    )
    p.add_argument("--depth-gap", type=int, default=5, help="--sequence: frames between the pairs compared")
    _add_input_options(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_eval)

    p = sub.add_parser("demo", help="render a synthetic room and reconstruct it with recon run")
    p.add_argument("--out", type=Path, default=None, help="folder for the sequence and the run (default: a temp dir)")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("train", help="train the pairwise model on raw sequences (no pose labels)")
    p.add_argument("sequences", type=Path, nargs="+", metavar="SEQ")
    p.add_argument("--out", type=Path, required=True, help="checkpoint folder; rerunning resumes from it")
    p.add_argument("--val", type=Path, action="append", default=[], help="validation sequence (monitoring only)")
    p.add_argument("--no-resume", action="store_true", help="start over even if --out has a checkpoint")
    _add_config_options(p)
    _add_input_options(p)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("pairs", help="evaluate a pairwise method on a sequence with ground truth")
    p.add_argument("sequence", type=Path)
    p.add_argument("--method", default="learned", help="learned, sift, sift-refit, orb, fpfh, odometry-hybrid, ...")
    p.add_argument("--gap", type=int, default=20, help="frames between the two views of a pair")
    p.add_argument("--stride", type=int, default=1, help="first frames of consecutive pairs are this far apart")
    p.add_argument("--checkpoint", type=Path, default=None, help="learned: weights (default: the shipped ones)")
    p.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE", help="method option, e.g. subsets_test=20"
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the summary as JSON")
    p.add_argument(
        "--color-registration",
        default="auto",
        metavar="MODE",
        help="colour-to-depth registration as in recon run: auto (default), off, or scale,shift_x,shift_y,baseline_x",
    )
    _add_input_options(p)
    p.set_defaults(func=_cmd_pairs)

    p = sub.add_parser("convert", help="convert a sequence to a TUM folder or a ROS 2 MCAP (depth lossless in mm)")
    p.add_argument("src", type=Path)
    p.add_argument("dst", type=Path, help="*.mcap for MCAP, anything else for a TUM folder")
    p.add_argument("--overwrite", action="store_true")
    _add_input_options(p)
    p.set_defaults(func=_cmd_convert)

    p = sub.add_parser("export", help="export a finished run in other formats")
    esub = p.add_subparsers(metavar="FORMAT")
    e = esub.add_parser("mcap", help="RUN_DIR/results.mcap: poses, trajectories, images and mesh for Foxglove")
    e.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    e.add_argument("--every", type=int, default=5, metavar="N", help="colour image of every N-th frame")
    e.add_argument("--sequence", type=Path, default=None, help="the input sequence (default: the one the run read)")
    e.set_defaults(func=_cmd_export_mcap)

    p = sub.add_parser("config", help="configuration tools")
    csub = p.add_subparsers(metavar="ACTION")
    d = csub.add_parser("dump", help="print the resolved configuration (the defaults when no options)")
    _add_config_options(d)
    d.set_defaults(func=_cmd_config_dump)
    return parser


def _add_config_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, action="append", default=[], help="YAML override file (repeatable)")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="e.g. train.steps=0"
    )


def _add_input_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy or a preset (tum-fr1, icl-nuim, ...)")
    p.add_argument("--depth-scale", type=float, default=None, help="raw depth units per metre")


def _input_options(args: argparse.Namespace) -> dict[str, Any]:
    options: dict[str, Any] = {}
    if getattr(args, "intrinsics", None):
        options["intrinsics"] = args.intrinsics
    if getattr(args, "depth_scale", None):
        options["depth_scale"] = args.depth_scale
    return options


def _print_json(data: Any) -> None:
    sys.stdout.write(json.dumps(data, indent=2) + "\n")


def _print_table(title: str, rows: list[tuple[str, Any]]) -> None:
    table = Table(title=title, show_header=False)
    table.add_column("key", style="bold")
    table.add_column("value")
    for key, value in rows:
        table.add_row(key, f"{value:.4f}" if isinstance(value, float) else str(value))
    console.print(table)


@contextlib.contextmanager
def _progress(label: str) -> Iterator[Callable[[int, int], None]]:
    """A rich progress bar; yields the ``progress(done, total)`` callback the stages accept."""
    columns = (*Progress.get_default_columns(), MofNCompleteColumn())
    with Progress(*columns, console=err_console, transient=True, **_NO_REDIRECT) as bar:
        task = bar.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield update


@contextlib.contextmanager
def _stage_progress() -> Iterator[Callable[[str, int, int], None]]:
    """One progress bar per pipeline stage; yields the pipeline's ``progress(stage, done, total)``."""
    columns = (*Progress.get_default_columns(), MofNCompleteColumn())
    with Progress(*columns, console=err_console, transient=True, **_NO_REDIRECT) as bar:
        tasks: dict[str, Any] = {}

        def update(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        yield update


def _cmd_run(args: argparse.Namespace) -> int:
    from recon.config import load_config
    from recon.pipeline import run_pipeline

    # --intrinsics / --depth-scale are the input section's keys (recorded in config.yaml); a --set of the same
    # key, given later, wins.
    inputs = [f"input.{key}={value}" for key, value in _input_options(args).items()]
    config = load_config(args.config, [*inputs, *args.overrides])
    out = args.out if args.out is not None else Path("runs") / args.sequence.resolve().name
    with _stage_progress() as progress:
        result = run_pipeline(args.sequence, out, config, force=args.force, progress=progress)
    _print_run_summary(result)
    return 0


def _print_run_summary(result: Any) -> None:  # recon.pipeline.RunResult
    for stage in result.stages:
        console.print(f"  {stage.name:<9} {stage.status:<7} {stage.wall_seconds:7.1f} s", highlight=False)
    if result.ate_rmse_m is not None:
        console.print(f"ATE RMSE: {result.ate_rmse_m * 100:.2f} cm", highlight=False)
    trust = result.report.get("trust", {})
    if trust and not trust.get("trusted", True):
        logger.warning("this reconstruction may be wrong: %s (report.html says more)", "; ".join(trust["reasons"]))
    for name in ("mesh.ply", "trajectory.tum", "report.html"):
        if name in result.outputs:
            console.print(f"{name}: {result.outputs[name]}", highlight=False)


def _cmd_batch(args: argparse.Namespace) -> int:
    from recon.batch import run_batch

    with _progress("sequences") as progress:
        summary = run_batch(
            args.spec,
            args.out,
            scheduler=args.scheduler,
            workers=args.workers,
            threads_per_worker=args.threads,
            retries=args.retries,
            progress=progress,
        )
    for row in summary.failed:
        err_console.print(f"failed: {row.name}: {row.error}", highlight=False, soft_wrap=True)
    console.print(f"{len(summary.ok)} ok, {len(summary.failed)} failed: {summary.paths['md']}", highlight=False)
    return 0 if summary.all_ok else 1


def _cmd_info(args: argparse.Namespace) -> int:
    from recon.describe import describe_sequence
    from recon.io import open_sequence

    info = describe_sequence(open_sequence(args.path, **_input_options(args)))
    if args.json:
        _print_json(info)
    else:
        _print_table(str(args.path), list(info.items()))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from recon.evaluate import ate, rpe
    from recon.io.formats.trajectory import read_trajectory

    gt, est = read_trajectory(args.gt), read_trajectory(args.est)
    try:
        a = ate(gt, est, max_dt=args.max_dt, align=not args.no_align)
        r = rpe(gt, est, delta=args.delta, unit=args.delta_unit, max_dt=args.max_dt)
    except ValueError as exc:  # no timestamps in common, too few poses
        raise ReconError(f"{args.est} vs {args.gt}: {exc}") from None
    result = {
        "matched": a.matched,
        "ate_rmse_m": a.rmse,
        "ate_mean_m": a.mean,
        "ate_median_m": a.median,
        "ate_max_m": a.max,
        "rpe_trans_rmse_m": r.trans_rmse,
        "rpe_trans_median_m": r.trans_median,
        "rpe_rot_rmse_deg": r.rot_rmse,
        "rpe_rot_median_deg": r.rot_median,
        "rpe_pairs": r.count,
    }
    if args.sequence is not None:
        result.update(_depth_scales(args, {"gt": gt, "est": est}))
    if args.json:
        _print_json(result)
    else:
        _print_table("ATE / RPE", list(result.items()))
    return 0


def _depth_scales(args: argparse.Namespace, trajectories: dict[str, Any]) -> dict[str, float]:
    """``{name}_depth_scale``: the scale of each trajectory's translations that ``--sequence``'s depth agrees with
    best (1: the trajectory has the depth's metric scale)."""
    from recon.evaluate import trajectory_depth_scale
    from recon.io import open_sequence

    sequence = open_sequence(args.sequence, **_input_options(args))
    out = {}
    for name, trajectory in trajectories.items():
        try:
            scale = trajectory_depth_scale(sequence, trajectory, args.depth_gap, max_dt=args.max_dt).scale
        except ValueError:
            raise ReconError(
                f"{args.sequence}: no frame pairs {args.depth_gap} apart have poses in the {name} trajectory "
                f"(timestamps within {args.max_dt} s)"
            ) from None
        out[f"{name}_depth_scale"] = scale
    return out


def _cmd_demo(args: argparse.Namespace) -> int:
    from recon.demo import demo_config, run_demo

    config = demo_config(args.overrides)
    with _stage_progress() as progress:
        result = run_demo(args.out, n_frames=args.frames, config=config, progress=progress)
    console.print(f"sequence: {result.sequence_dir}", highlight=False)
    _print_run_summary(result.run)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from recon.config import load_config
    from recon.io import open_sequence
    from recon.train import train

    config = load_config(args.config, args.overrides)
    options = _input_options(args)
    sequences = [open_sequence(path, **options) for path in args.sequences]
    val = [open_sequence(path, **options) for path in args.val]
    with _progress("training") as progress:

        def report(p) -> None:  # noqa: ANN001  (recon.train.TrainProgress)
            progress(p.step, p.steps)
            console.print(
                f"step {p.step}/{p.steps}  loss {p.losses.get('total', float('nan')):.4f}  "
                f"{p.pairs_per_s:.2f} pairs/s  {p.seconds_per_step:.2f} s/step"
                + (f"  val {p.validation}" if p.validation else ""),
                highlight=False,
            )

        result = train(sequences, config, args.out, val_sequences=val, resume=not args.no_resume, progress=report)
    console.print(f"model: {result.model_path}")
    return 0


def _cmd_pairs(args: argparse.Namespace) -> int:
    from recon.config import InputConfig
    from recon.io import open_sequence
    from recon.io.formats.json import write_json
    from recon.pairwise import make_method
    from recon.pairwise.evaluation import evaluate_pairs, format_summary_table
    from recon.stages.prepare import apply_color_registration

    options: dict[str, Any] = dict(_parse_option(item) for item in args.option)
    if args.checkpoint is not None:
        options["checkpoint"] = args.checkpoint
    method = make_method(args.method, **options)
    sequence = open_sequence(args.sequence, **_input_options(args))
    sequence, registration = apply_color_registration(sequence, InputConfig(color_registration=args.color_registration))
    if registration is not None and registration.get("applied", True):
        console.print(f"colour registered to depth: scale {registration['scale']:.4f}", highlight=False)
    with _progress(f"pairs ({args.method})") as progress:
        evaluation = evaluate_pairs(sequence, method, gap=args.gap, stride=args.stride, progress=progress)
    sys.stdout.write(format_summary_table({args.method: evaluation.summary}) + "\n")
    if args.json is not None:
        write_json(args.json, evaluation.summary)
    return 0


def _parse_option(item: str) -> tuple[str, Any]:
    """``key=value`` with the value read as YAML (numbers, booleans, strings)."""
    import yaml

    if "=" not in item:
        raise ReconError(f"--option {item}: expected key=value")
    key, value = item.split("=", 1)
    return key, yaml.safe_load(value)


def _cmd_convert(args: argparse.Namespace) -> int:
    from recon.io import open_sequence
    from recon.io.convert import convert_sequence, output_format

    sequence = open_sequence(args.src, **_input_options(args))
    fmt = output_format(args.dst)
    out = convert_sequence(sequence, args.dst, fmt, overwrite=args.overwrite)
    console.print(f"wrote {len(sequence)} frames as {fmt}: {out}")
    return 0


def _cmd_export_mcap(args: argparse.Namespace) -> int:
    from recon.stages.export.mcap import export_run_mcap

    if args.every < 1:
        raise ReconError(f"--every {args.every}: must be at least 1")
    out = export_run_mcap(args.run_dir, sequence_path=args.sequence, image_every=args.every)
    console.print(f"wrote {out}", highlight=False)
    return 0


def _cmd_config_dump(args: argparse.Namespace) -> int:
    from recon.config import load_config, to_yaml

    sys.stdout.write(to_yaml(load_config(args.config, args.overrides)))
    return 0


def entry() -> None:
    """The console script (and ``python -m recon.cli``): ``main``'s status as the process's exit code."""
    status = main()
    # Everything is written by now. Without this, the interpreter's last collections walk every object of
    # torch's and Open3D's modules (0.7 s of a 9 s run on a short sequence) only to free memory the OS takes
    # back anyway; at-exit handlers still run.
    gc.freeze()
    sys.exit(status)


if __name__ == "__main__":
    entry()
