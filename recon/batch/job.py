"""One sequence on a Dask worker: the job record, running ``recon run``'s pipeline, thread limits and pinning.

**Isolation**: the job catches every exception of its sequence and returns it as data, so one failing sequence
never touches another; each failure is also written, with its traceback, to the run directory's error file.
A job's worker keeps to its share of the cores (compute threads of torch, BLAS, OpenCV, Open3D's TBB).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from recon.batch.summary import ERROR_NAME, MARKER_NAME, REPORT_NAME, one_line, read_result, report_metrics
from recon.errors import ReconError, RunDirError
from recon.io.formats.json import write_json

logger = logging.getLogger(__name__)

THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclass(frozen=True)
class Job:
    """Everything a worker needs to run one sequence (plain data: it is pickled to the worker)."""

    name: str
    path: str
    run_dir: str
    config_files: tuple[str, ...]
    overrides: tuple[str, ...]
    fingerprint: str
    threads: int
    pinning: tuple[tuple[int, ...], ...] | None
    """Local clusters: the cores of worker ``i`` (by its name), so that TBB and friends see only those."""
    attempt: int = 1


def execute_job(job: Job) -> dict[str, Any]:
    """Run one sequence on a worker; never raises for a failure of the sequence itself.

    Returns the marker dict (``status: ok``) or a failure dict (``status: failed``, ``error``, ``traceback``).
    A complete result already there (a task rerun after its worker died) is returned without running again.
    """
    run_dir = Path(job.run_dir)
    done = read_result(run_dir, job.fingerprint)
    if done is not None:
        return done
    start = time.perf_counter()
    try:
        (run_dir / MARKER_NAME).unlink(missing_ok=True)  # a stale marker (other config): never beside a new run
        _limit_threads(job.threads, job.pinning)
        report = _run_pipeline(job)
    except Exception as exc:
        return _failure(job, exc, time.perf_counter() - start)
    marker = {
        "name": job.name,
        "status": "ok",
        "path": job.path,
        "fingerprint": job.fingerprint,
        "wall_s": round(time.perf_counter() - start, 3),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "attempt": job.attempt,
        **report_metrics(report),
    }
    write_json(run_dir / MARKER_NAME, marker)
    with contextlib.suppress(FileNotFoundError):
        (run_dir / ERROR_NAME).unlink()
    return marker


def _run_pipeline(job: Job) -> dict[str, Any]:
    """The real ``recon run`` pipeline into the job's run directory; returns its parsed ``report.json``."""
    from recon.config import load_config
    from recon.pipeline import run_pipeline

    config = load_config([Path(f) for f in job.config_files], list(job.overrides))
    run_pipeline(Path(job.path), Path(job.run_dir), config=config)
    return json.loads((Path(job.run_dir) / REPORT_NAME).read_text(encoding="utf-8"))


def retryable(exc: BaseException) -> bool:
    """Whether another attempt could succeed: not for a user's mistake (bad input, config or checkpoint: a
    ``ReconError``), which fails the same way every time; yes for anything else, and for a run directory that
    another process held (``RunDirError``), which may be free by then."""
    return isinstance(exc, RunDirError) or not isinstance(exc, ReconError)


def _failure(job: Job, exc: BaseException, wall_s: float) -> dict[str, Any]:
    """The failure dict of an attempt, also written (with the traceback) to the run directory's error file."""
    logger.warning("%s: attempt %d failed: %s", job.name, job.attempt, one_line(exc))
    failure = {
        "name": job.name,
        "status": "failed",
        "error": one_line(exc),
        "wall_s": round(wall_s, 3),
        "attempt": job.attempt,
        "retryable": retryable(exc),
    }
    trace = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    with contextlib.suppress(OSError):
        write_json(Path(job.run_dir) / ERROR_NAME, {**failure, "traceback": trace})
    return failure


_limited: tuple[int, tuple[int, ...] | None] | None = None


def _limit_threads(threads: int, pinning: tuple[tuple[int, ...], ...] | None) -> None:
    """Keep this worker process to ``threads`` compute threads (torch, OpenCV, BLAS env, and with
    ``pinning`` the CPU affinity, which Open3D's TBB pool and OpenMP size themselves by)."""
    global _limited
    cores = _worker_cores(pinning)
    if _limited != (threads, cores) and cores is not None:
        for tid in map(int, os.listdir("/proc/self/task")):
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, cores)
    for var in THREAD_ENV_VARS:
        os.environ[var] = str(threads)
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    with contextlib.suppress(ImportError):
        import cv2

        cv2.setNumThreads(threads)
    _limited = (threads, cores)


def _worker_cores(pinning: tuple[tuple[int, ...], ...] | None) -> tuple[int, ...] | None:
    if not pinning or not hasattr(os, "sched_setaffinity"):
        return None
    from distributed import get_worker

    name = get_worker().name
    return pinning[name % len(pinning)] if isinstance(name, int) else None
