"""Running a batch: ``run_batch`` skips complete sequences, submits the rest to Dask, retries, summarises.

- **Isolation**: a worker that dies (a segfault, the OOM killer, ``kill -9``) is replaced by its nanny and Dask
  reruns its task elsewhere; a task that kills ``distributed.scheduler.allowed-failures`` + 1 workers (3 + 1 by
  default) becomes ``KilledWorker`` and is recorded as failed. Failed attempts are retried ``retries`` times,
  then recorded with their error; a ``ReconError`` (bad input, config or checkpoint) is not retried
  (``recon.batch.job.retryable``).
- **Resumption**: a rerun skips complete sequences (``recon.batch.summary.read_result``) without starting a
  cluster when nothing is left, and redoes only what is missing or failed (the pipeline itself resumes per
  stage).

Scripts that start the local cluster need an ``if __name__ == "__main__":`` guard (worker processes are
spawned and import the main module).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import time
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from recon.batch.cluster import dask_client, plan_local_cluster
from recon.batch.job import Job, execute_job
from recon.batch.spec import BatchSpec, load_spec
from recon.batch.summary import ERROR_NAME, BatchSummary, SequenceResult, one_line, read_result, write_summaries
from recon.errors import ReconError
from recon.io.formats.json import write_json

__all__ = ["run_batch"]

logger = logging.getLogger(__name__)

Progress = Callable[[int, int], None]
"""``progress(done, total)``: called once at the start (sequences already complete) and after each sequence."""


def _run_jobs(client: Any, jobs: list[Job], retries: int, on_result: Callable[[SequenceResult], None]) -> None:
    """Submit ``jobs``, retry failed attempts up to ``retries`` times, report each final result."""
    from distributed import as_completed

    pending: dict[str, Job] = {}
    spent: dict[str, float] = {}
    queue = as_completed()
    for job in jobs:
        queue.add(_submit(client, job, pending))
    for future in queue:
        job = pending.pop(future.key)
        outcome = _outcome(future, job)
        future.release()
        spent[job.name] = spent.get(job.name, 0.0) + (outcome.wall_s or 0.0)
        if outcome.status != "ok" and outcome.retryable and job.attempt <= retries:
            logger.warning("%s: retrying (attempt %d of %d): %s", job.name, job.attempt + 1, retries + 1, outcome.error)
            queue.add(_submit(client, dataclasses.replace(job, attempt=job.attempt + 1), pending))
            continue
        if outcome.status != "ok":
            outcome.wall_s = round(spent[job.name], 3)
        on_result(outcome)


def _submit(client: Any, job: Job, pending: dict[str, Job]) -> Any:
    key = f"recon-batch-{job.name}-{uuid.uuid4().hex[:8]}-try{job.attempt}"
    pending[key] = job
    return client.submit(execute_job, job, key=key, pure=False)


def _outcome(future: Any, job: Job) -> SequenceResult:
    """The ``SequenceResult`` of one finished attempt (a worker death arrives as an exception here)."""
    from distributed import KilledWorker

    try:
        data = future.result()
    except KilledWorker:
        error = "KilledWorker: the sequence's worker process died every time it ran (crash or out of memory)"
        logger.warning("%s: %s", job.name, error)
        with contextlib.suppress(OSError):
            write_json(Path(job.run_dir) / ERROR_NAME, {"name": job.name, "status": "failed", "error": error})
        return SequenceResult(job.name, "failed", job.path, error=error, attempts=job.attempt, retryable=False)
    except Exception as exc:  # the task could not run at all (lost scheduler, unpicklable result)
        logger.warning("%s: %s", job.name, one_line(exc))
        return SequenceResult(job.name, "failed", job.path, error=one_line(exc), attempts=job.attempt)
    return _result_from(data, job)


def _result_from(data: Mapping[str, Any], job: Job, cached: bool = False) -> SequenceResult:
    ok = data.get("status") == "ok"
    return SequenceResult(
        name=job.name,
        status="ok" if ok else "failed",
        path=job.path,
        frames=data.get("frames") if ok else None,
        wall_s=data.get("wall_s"),
        ate_rmse_m=data.get("ate_rmse_m") if ok else None,
        error=None if ok else str(data.get("error")),
        attempts=0 if cached else job.attempt,
        cached=cached,
        retryable=bool(data.get("retryable", True)),
    )


def run_batch(
    spec: BatchSpec | Path | str,
    out_dir: Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    threads_per_worker: int | None = None,
    retries: int = 1,
    progress: Progress | None = None,
) -> BatchSummary:
    """Run ``recon run``'s pipeline on every sequence of ``spec`` into ``out_dir/<name>/``; write the summaries.

    ``spec``: a ``BatchSpec``, or a YAML file / glob for ``load_spec``. ``scheduler``: ``tcp://HOST:PORT`` of a
    running Dask scheduler (its workers must see the same paths); None starts a loopback ``LocalCluster``
    sized by ``plan_local_cluster(workers, threads_per_worker)``. On a remote cluster ``threads_per_worker``
    (default 1) is the compute threads each task uses. ``retries``: extra attempts after a failed one.
    Sequences complete from an earlier run are skipped; no cluster starts when nothing is left to do.
    A failing sequence never raises: see ``BatchSummary.failed``.
    """
    start = time.perf_counter()
    spec = spec if isinstance(spec, BatchSpec) else load_spec(spec)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, SequenceResult] = {}
    jobs = _prepare(spec, out_dir, results)
    total = len(spec.sequences)
    plan = None if scheduler else plan_local_cluster(workers, threads_per_worker, len(jobs))
    engine = scheduler or (plan.describe() if plan else "")
    _report_progress(progress, results, total)
    if jobs:
        threads = plan.threads_per_worker if plan else max(1, threads_per_worker or 1)
        jobs = [dataclasses.replace(j, threads=threads, pinning=plan.pinning if plan else None) for j in jobs]
        logger.info("batch: %d of %d sequences to run on %s", len(jobs), total, engine)

        def on_result(result: SequenceResult) -> None:
            results[result.name] = result
            logger.info("%s: %s%s", result.name, result.status, f" ({result.error})" if result.error else "")
            _report_progress(progress, results, total)

        with dask_client(scheduler, plan) as client:
            _run_jobs(client, jobs, max(0, retries), on_result)
    rows = [results[s.name] for s in spec.sequences]
    summary = BatchSummary(out_dir, rows, time.perf_counter() - start, engine)
    write_summaries(summary)
    return summary


def _prepare(spec: BatchSpec, out_dir: Path, results: dict[str, SequenceResult]) -> list[Job]:
    """Jobs for the sequences left to run; complete ones and config errors go straight into ``results``."""
    jobs = []
    for sequence in spec.sequences:
        files, overrides = spec.sequence_config(sequence)
        job = Job(
            name=sequence.name,
            path=str(sequence.path.expanduser().resolve()),
            run_dir=str((out_dir / sequence.name).resolve()),
            config_files=tuple(str(f.resolve()) for f in files),
            overrides=overrides,
            fingerprint="",
            threads=1,
            pinning=None,
        )
        try:
            job = dataclasses.replace(job, fingerprint=_fingerprint(job))
        except ReconError as exc:
            results[job.name] = SequenceResult(job.name, "failed", job.path, error=one_line(exc), attempts=0)
            continue
        done = read_result(Path(job.run_dir), job.fingerprint)
        if done is not None:
            logger.info("%s: complete from an earlier run, skipped", job.name)
            results[job.name] = _result_from(done, job, cached=True)
            continue
        try:
            Path(job.run_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            results[job.name] = SequenceResult(job.name, "failed", job.path, error=one_line(exc), attempts=0)
            continue
        jobs.append(job)
    return jobs


def _fingerprint(job: Job) -> str:
    """Hash of the sequence path and its resolved config (raises ConfigError for a bad config)."""
    from recon.config import config_dict, load_config

    config = config_dict(load_config([Path(f) for f in job.config_files], list(job.overrides)))
    text = json.dumps({"path": job.path, "config": config}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _report_progress(progress: Progress | None, results: Mapping[str, SequenceResult], total: int) -> None:
    if progress is not None:
        progress(len(results), total)
