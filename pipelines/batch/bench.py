"""Batch benchmark: the same sequences as sequential ``recon run`` calls and as one ``recon batch``, in one run.

    python pipelines/batch/bench.py --out runs/bench-batch

1. Renders ``--sequences`` synthetic TUM sequences (``recon.synthetic``, seeds 0, 1, ...) under
   ``OUT/sequences`` (kept for reruns).
2. Sequential: one ``recon run SEQ --out OUT/sequential/<name> --set ...`` process per sequence, one after
   the other (fresh run directories, so nothing is cached).
3. Batch: ``recon.batch.run_batch`` on the default local Dask cluster into ``OUT/batch`` (fresh too).
4. Prints both wall times, the speed-up, the CPU time (user + system, this process and its children), the
   peak memory of each (RSS summed over this process and all its child processes, sampled every 0.1 s;
   shared libraries count once per process) and checks that both produced the same frames and ATE per
   sequence. Writes ``OUT/bench.json``.

Glue only: the pipeline is ``recon run`` / ``recon.pipeline``, the engine ``recon.batch``.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from functools import cache
from pathlib import Path
from typing import Any

import psutil

from recon.batch import BatchSpec, SequenceSpec, plan_local_cluster, report_metrics, run_batch
from recon.config import ModelConfig
from recon.io.formats.json import read_json, write_json
from recon.model.precision import cpu_summary, precision_report
from recon.synthetic import SyntheticConfig, write_synthetic

DEFAULT_OVERRIDES = ["train.steps=0"]
"""The default ``recon run`` pipeline (learned pairs + refinement, loops, pose graph, TSDF) without the train stage."""
"""The shipped weights are not retrained; SIFT + refit registration (the baseline to beat) keeps a run short."""


def main() -> int:
    args = _parse_args()
    out: Path = args.out
    overrides = args.set or DEFAULT_OVERRIDES
    sequences = _make_sequences(out / "sequences", args.sequences, args.frames, args.width, args.height)
    print(
        f"{len(sequences)} sequences of {args.frames} frames at {args.width}x{args.height}; --set {' '.join(overrides)}"
    )
    print(f"cores: {len(os.sched_getaffinity(0))}; load average: {os.getloadavg()[0]:.2f}")
    print(cpu_summary(precision_report(ModelConfig.precision)))

    sequential_dir = _fresh(out / "sequential")
    with _peak_memory() as seq_peak, _cpu_seconds() as seq_cpu:
        start = time.perf_counter()
        for path in sequences:
            _recon_run(path, sequential_dir / path.name, overrides)
        sequential_s = time.perf_counter() - start
    print(
        f"sequential recon run x{len(sequences)}: {sequential_s:.1f} s, {seq_cpu[0]:.0f} CPU-s, "
        f"peak memory {seq_peak[0] / 2**20:.0f} MiB, load average {os.getloadavg()[0]:.2f}"
    )

    plan = plan_local_cluster(n_sequences=len(sequences))
    spec = BatchSpec(tuple(SequenceSpec(p, p.name) for p in sequences), overrides=tuple(overrides))
    batch_dir = _fresh(out / "batch")
    with _peak_memory() as batch_peak, _cpu_seconds() as batch_cpu:
        summary = run_batch(spec, batch_dir, retries=0)
    print(
        f"batch ({plan.describe()}): {summary.wall_s:.1f} s, {batch_cpu[0]:.0f} CPU-s, "
        f"peak memory {batch_peak[0] / 2**20:.0f} MiB, load average {os.getloadavg()[0]:.2f}"
    )
    for row in summary.failed:
        print(f"  FAILED {row.name}: {row.error}", file=sys.stderr)

    speedup = sequential_s / summary.wall_s
    same = _compare(sequential_dir, batch_dir, [p.name for p in sequences])
    print(f"speed-up: {speedup:.2f}x; same frames and ATE per sequence: {same}")
    write_json(
        out / "bench.json",
        {
            "sequences": len(sequences),
            "frames": args.frames,
            "size": [args.width, args.height],
            "overrides": overrides,
            "sequential_s": sequential_s,
            "batch_s": summary.wall_s,
            "speedup": speedup,
            "sequential_cpu_s": seq_cpu[0],
            "batch_cpu_s": batch_cpu[0],
            "sequential_peak_rss_mib": seq_peak[0] / 2**20,
            "batch_peak_rss_mib": batch_peak[0] / 2**20,
            "engine": plan.describe(),
            "batch_ok": len(summary.ok),
            "same_results": same,
            "cpu": precision_report(ModelConfig.precision),
            "load_average_1min": os.getloadavg()[0],
        },
    )
    return 0 if summary.all_ok and same else 1


def _parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("runs/bench-batch"))
    parser.add_argument("--sequences", type=int, default=4)
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    return parser.parse_args()


def _make_sequences(root: Path, count: int, frames: int, width: int, height: int) -> list[Path]:
    paths = []
    for seed in range(count):
        folder = root / f"room-{seed}-{frames}f-{width}x{height}"
        if not (folder / "rgb.txt").is_file():  # rgb.txt is written last: its presence means complete
            write_synthetic(folder, SyntheticConfig(n_frames=frames, width=width, height=height, seed=seed))
        paths.append(folder)
    return paths


def _fresh(folder: Path) -> Path:
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    return folder


def _recon_run(sequence: Path, run_dir: Path, overrides: list[str]) -> None:
    """One ``recon run`` process, as a user would call it from a shell loop."""
    if _has_run_command():
        command = [sys.executable, "-m", "recon.cli", "run", str(sequence), "--out", str(run_dir)]
        for item in overrides:
            command += ["--set", item]
    else:  # the CLI command is not wired yet: the same function in a fresh interpreter
        command = [sys.executable, "-c", _RUN_SCRIPT, str(sequence), str(run_dir), *overrides]
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL)


_RUN_SCRIPT = """
import sys
from recon.config import load_config
from recon.pipeline import run_pipeline
run_pipeline(sys.argv[1], sys.argv[2], load_config(overrides=sys.argv[3:]))
"""


@cache
def _has_run_command() -> bool:
    probe = subprocess.run([sys.executable, "-m", "recon.cli", "run", "--help"], capture_output=True)
    if probe.returncode != 0:
        print("note: no `recon run` command yet; each sequential run is run_pipeline in its own interpreter")
    return probe.returncode == 0


@contextmanager
def _peak_memory(interval: float = 0.1) -> Iterator[list[int]]:
    """Yields ``[peak]``: the largest RSS sum over this process and its descendants seen while inside."""
    peak = [0]
    stop = threading.Event()
    me = psutil.Process()

    def sample() -> None:
        while not stop.is_set():
            total = 0
            for proc in [me, *me.children(recursive=True)]:
                with suppress(psutil.Error):  # exited between listing and reading
                    total += proc.memory_info().rss
            peak[0] = max(peak[0], total)
            stop.wait(interval)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    try:
        yield peak
    finally:
        stop.set()
        thread.join()


@contextmanager
def _cpu_seconds() -> Iterator[list[float]]:
    """Yields ``[seconds]``: user + system CPU time of this process and its finished children while inside."""

    def total() -> float:
        own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime

    result = [0.0]
    before = total()
    try:
        yield result
    finally:
        result[0] = total() - before


def _compare(first: Path, second: Path, names: list[str]) -> bool:
    """True when both runs report the same frame count and ATE (to 0.1 mm) for every sequence."""
    same = True
    for name in names:
        a, b = (_metrics(read_json(d / name / "report.json")) for d in (first, second))
        if a != b:
            print(f"  {name}: sequential {a} vs batch {b}", file=sys.stderr)
            same = False
    return same


def _metrics(report: dict[str, Any]) -> tuple[Any, Any]:
    m = report_metrics(report)
    ate = m["ate_rmse_m"]
    return m["frames"], None if ate is None else round(ate, 4)


if __name__ == "__main__":
    sys.exit(main())
