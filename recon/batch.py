"""Many sequences on Dask: ``recon run``'s pipeline once per sequence, isolated, retried and resumable.

- **Spec**: a YAML file listing sequences (``load_spec``), or a glob of sequence paths. Each sequence runs
  ``recon.pipeline.run_pipeline`` into ``OUT/<name>/``, its run directory.
- **Engine**: Dask distributed. By default a ``LocalCluster`` on 127.0.0.1 without a dashboard, sized by
  ``plan_local_cluster``: one sequence at a time per worker process, ``threads_per_worker`` compute
  threads each (torch, BLAS, OpenCV, Open3D's TBB), and workers x threads = the usable cores. With
  ``scheduler="tcp://HOST:PORT"`` the same jobs go to an existing Dask cluster instead.
- **Isolation**: the job catches every exception of its sequence and returns it as data, so one failing
  sequence never touches another. A worker that dies (a segfault, the OOM killer, ``kill -9``) is
  replaced by its nanny and Dask reruns its task elsewhere; a task that kills
  ``distributed.scheduler.allowed-failures`` + 1 workers (3 + 1 by default) becomes ``KilledWorker`` and is
  recorded as failed. Failed attempts are retried ``retries`` times, then recorded with their error.
- **Resumption**: a sequence is complete when its ``report.json`` (the pipeline's last output) parses AND
  the marker ``batch_result.json``, written atomically by the job after the pipeline returned, matches the
  sequence's path and resolved config. A rerun skips complete sequences without starting a cluster when
  nothing is left, and redoes only what is missing or failed (the pipeline itself resumes per stage).
- **Summary**: ``OUT/summary.{csv,json,md}``, one row per sequence plus totals, all written atomically.

Dask is the ``batch`` extra (``pip install 'recon[batch]'``) and is imported only when a batch runs.
Scripts that start the local cluster need an ``if __name__ == "__main__":`` guard (worker processes are
spawned and import the main module).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import glob
import hashlib
import io
import json
import logging
import math
import os
import re
import time
import traceback
import uuid
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from recon.errors import ConfigError, InputError, ReconError

__all__ = [
    "BatchSpec",
    "BatchSummary",
    "ClusterPlan",
    "SequenceResult",
    "SequenceSpec",
    "load_spec",
    "plan_local_cluster",
    "read_result",
    "report_metrics",
    "run_batch",
    "write_summaries",
]

logger = logging.getLogger(__name__)

MARKER_NAME = "batch_result.json"
"""Written atomically into a sequence's run directory after its pipeline finished: the completion mark."""
ERROR_NAME = "batch_error.json"
"""Written into a sequence's run directory when its last attempt failed: every attempt's error and traceback."""
REPORT_NAME = "report.json"
"""The pipeline's final output in a run directory."""
SUMMARY_NAMES = ("summary.csv", "summary.json", "summary.md")
SUMMARY_COLUMNS = ("name", "status", "frames", "wall_s", "ate_rmse_m", "error", "attempts", "cached", "path")

WORKER_MEMORY_BYTES = 2 << 30
"""Memory budgeted per local worker when sizing the cluster (a pipeline run on these inputs peaks well below)."""
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_SPEC_KEYS = {"config", "overrides", "sequences"}
_SEQUENCE_KEYS = {"path", "name", "config", "overrides"}
_INSTALL_HINT = "recon batch needs Dask distributed: pip install 'recon[batch]'"

Progress = Callable[[int, int], None]
"""``progress(done, total)``: called once at the start (sequences already complete) and after each sequence."""


# --------------------------------------------------------------------------------------------------- spec


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of a batch: where it is, its result folder's name, and its own config on top of the batch's."""

    path: Path
    name: str
    config_files: tuple[Path, ...] = ()
    """YAML config files applied after the batch's files."""
    overrides: tuple[str, ...] = ()
    """``section.key=value`` overrides applied after the batch's overrides."""


@dataclass(frozen=True)
class BatchSpec:
    """The sequences of a batch and the config every one of them starts from."""

    sequences: tuple[SequenceSpec, ...]
    config_files: tuple[Path, ...] = ()
    overrides: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        names = [s.name for s in self.sequences]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ConfigError(f"batch spec: sequence names must be unique, repeated: {', '.join(duplicates)}")
        for name in names:
            _check_name(name)

    @classmethod
    def from_paths(
        cls, paths: list[str | Path], config_files: tuple[Path, ...] = (), overrides: tuple[str, ...] = ()
    ) -> BatchSpec:
        """Sequences named after their folders (or files, without suffix), made unique with parent folders."""
        paths = [Path(p) for p in paths]
        names = _unique_names(paths)
        return cls(tuple(SequenceSpec(p, n) for p, n in zip(paths, names, strict=True)), config_files, overrides)

    def sequence_config(self, sequence: SequenceSpec) -> tuple[tuple[Path, ...], tuple[str, ...]]:
        """Config files and overrides of one sequence: the batch's, then the sequence's own."""
        return self.config_files + sequence.config_files, self.overrides + sequence.overrides


def load_spec(path_or_glob: str | Path) -> BatchSpec:
    """A ``BatchSpec`` from a YAML file (``.yaml`` / ``.yml``) or a glob of sequence paths.

    YAML layout (paths relative to the YAML file's folder; unknown keys are an error)::

        config: [cpu.yaml]              # optional: config files for every sequence
        overrides: {train.steps: 0}     # optional: overrides for every sequence (mapping or list of k=v)
        sequences:
          - data/fr1_desk               # a bare path: named after its folder
          - path: data/fr2_xyz
            name: xyz                   # optional: the result folder OUT/<name>/
            overrides: [fuse.voxel_size=0.02]

    A glob (``data/*/``, ``runs/**/*.mcap``) gives one sequence per match, sorted, named after the match.
    Raises ConfigError for a malformed spec, InputError for a missing file or a glob matching nothing.
    """
    text = str(path_or_glob)
    path = Path(path_or_glob)
    if path.suffix.lower() in (".yaml", ".yml"):
        if not path.is_file():
            raise InputError(path, "batch spec not found")
        return _spec_from_yaml(path)
    if glob.has_magic(text):
        matches = sorted(glob.glob(text, recursive=True))
        if not matches:
            raise InputError(text, "no sequence matches this glob")
        return BatchSpec.from_paths([Path(m) for m in matches])
    raise InputError(path, "not a batch spec: give a .yaml file listing sequences or a glob such as 'DIR/*'")


def _spec_from_yaml(path: Path) -> BatchSpec:
    import yaml

    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("sequences"), list) or not data["sequences"]:
        raise ConfigError(f"{path}: expected a mapping with a non-empty 'sequences' list")
    _check_keys(data, _SPEC_KEYS, str(path))
    base = path.parent
    entries = [_sequence_entry(item, base, f"{path}: sequences[{i}]") for i, item in enumerate(data["sequences"])]
    names = _unique_names([p for p, _, _, _ in entries])
    sequences = tuple(
        SequenceSpec(p, name or default, files, overrides)
        for (p, name, files, overrides), default in zip(entries, names, strict=True)
    )
    return BatchSpec(
        sequences,
        _config_files(data.get("config"), base, f"{path}: config"),
        _overrides(data.get("overrides"), f"{path}: overrides"),
    )


def _sequence_entry(item: Any, base: Path, where: str) -> tuple[Path, str | None, tuple[Path, ...], tuple[str, ...]]:
    if isinstance(item, str):
        item = {"path": item}
    if not isinstance(item, Mapping) or not isinstance(item.get("path"), str):
        raise ConfigError(f"{where}: expected a path or a mapping with 'path'")
    _check_keys(item, _SEQUENCE_KEYS, where)
    name = item.get("name")
    if name is not None and not isinstance(name, str):
        raise ConfigError(f"{where}: name must be a string")
    return (
        _resolve(item["path"], base),
        name,
        _config_files(item.get("config"), base, f"{where}: config"),
        _overrides(item.get("overrides"), f"{where}: overrides"),
    )


def _check_keys(data: Mapping, allowed: set[str], where: str) -> None:
    unknown = sorted(set(map(str, data)) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(allowed))})")


def _config_files(value: Any, base: Path, where: str) -> tuple[Path, ...]:
    if value is None:
        return ()
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not all(isinstance(v, str) for v in items):
        raise ConfigError(f"{where}: expected a file name or a list of them")
    return tuple(_resolve(v, base) for v in items)


def _overrides(value: Any, where: str) -> tuple[str, ...]:
    """``section.key=value`` strings from a list of them or a (nested) mapping."""
    if value is None:
        return ()
    if isinstance(value, Mapping):
        return tuple(f"{key}={_yaml_value(v)}" for key, v in _flatten(value))
    if isinstance(value, list) and all(isinstance(v, str) and "=" in v for v in value):
        return tuple(value)
    raise ConfigError(f"{where}: expected a mapping or a list of section.key=value")


def _flatten(mapping: Mapping, prefix: str = "") -> Iterator[tuple[str, Any]]:
    for key, value in mapping.items():
        if isinstance(value, Mapping):
            yield from _flatten(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value


def _yaml_value(value: Any) -> str:
    """A scalar as it reads in a dotlist (``True`` -> ``true``, lists as flow YAML)."""
    return json.dumps(value) if isinstance(value, bool | list | type(None)) else str(value)


def _resolve(text: str, base: Path) -> Path:
    path = Path(text).expanduser()
    return path if path.is_absolute() else base / path


def _check_name(name: str) -> None:
    if not _NAME_RE.match(name) or name in SUMMARY_NAMES:
        raise ConfigError(f"batch spec: {name!r} is not a usable result folder name (letters, digits, . _ -)")


def _unique_names(paths: list[Path]) -> list[str]:
    """Folder (or file stem) names, with parent folders prefixed where two would clash."""
    parts = [_safe_parts(p) for p in paths]
    depth = [1] * len(paths)
    while True:
        names = ["-".join(p[-d:]) for p, d in zip(parts, depth, strict=True)]
        clashes = {n for n in names if names.count(n) > 1}
        grow = [i for i, n in enumerate(names) if n in clashes and depth[i] < len(parts[i])]
        if not grow:
            return names
        for i in grow:
            depth[i] += 1


def _safe_parts(path: Path) -> list[str]:
    resolved = path.expanduser().resolve()
    parts = [*resolved.parent.parts[1:], resolved.stem if resolved.is_file() else resolved.name]
    return [re.sub(r"[^A-Za-z0-9._-]+", "_", p).lstrip("._-") or "seq" for p in parts]


# ------------------------------------------------------------------------------------------------- results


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


# ---------------------------------------------------------------------------------------------- the job


@dataclass(frozen=True)
class _Job:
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


def _execute(job: _Job) -> dict[str, Any]:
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
    _write_json(run_dir / MARKER_NAME, marker)
    with contextlib.suppress(FileNotFoundError):
        (run_dir / ERROR_NAME).unlink()
    return marker


def _run_pipeline(job: _Job) -> dict[str, Any]:
    """The real ``recon run`` pipeline into the job's run directory; returns its parsed ``report.json``."""
    from recon.config import load_config
    from recon.pipeline import run_pipeline

    config = load_config([Path(f) for f in job.config_files], list(job.overrides))
    run_pipeline(Path(job.path), Path(job.run_dir), config=config)
    return json.loads((Path(job.run_dir) / REPORT_NAME).read_text(encoding="utf-8"))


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


def _failure(job: _Job, exc: BaseException, wall_s: float) -> dict[str, Any]:
    """The failure dict of an attempt, also written (with the traceback) to the run directory's error file."""
    logger.warning("%s: attempt %d failed: %s", job.name, job.attempt, _one_line(exc))
    failure = {
        "name": job.name,
        "status": "failed",
        "error": _one_line(exc),
        "wall_s": round(wall_s, 3),
        "attempt": job.attempt,
        "retryable": not isinstance(exc, ConfigError),
    }
    trace = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    with contextlib.suppress(OSError):
        _write_json(Path(job.run_dir) / ERROR_NAME, {**failure, "traceback": trace})
    return failure


def _one_line(exc: BaseException, limit: int = 500) -> str:
    """``Type: message`` on one line, at most ``limit`` characters (the traceback goes to the error file)."""
    text = " ".join(str(exc).split())
    line = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    return line if len(line) <= limit else line[: limit - 3] + "..."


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


# ------------------------------------------------------------------------------------------------ engine


@dataclass(frozen=True)
class ClusterPlan:
    """How a local cluster is sized: ``workers`` processes x ``threads_per_worker`` compute threads each."""

    workers: int
    threads_per_worker: int
    cores: tuple[int, ...]
    """The cores this process may use (its CPU affinity)."""
    pinning: tuple[tuple[int, ...], ...] | None
    """Cores of each worker, when workers x threads fit the cores; None when oversubscribed on purpose."""

    def describe(self) -> str:
        pinned = ", pinned" if self.pinning else ""
        return f"local: {self.workers} workers x {self.threads_per_worker} thread(s) on {len(self.cores)} cores{pinned}"


def plan_local_cluster(
    workers: int | None = None, threads_per_worker: int | None = None, n_sequences: int | None = None
) -> ClusterPlan:
    """Size the local cluster so that workers x threads = the usable cores and no library oversubscribes.

    Each worker runs one sequence at a time with ``threads_per_worker`` compute threads (default 1: whole
    sequences are independent, while one pipeline leaves cores idle in its serial, Python and I/O parts, so
    processes scale better than threads). Workers default to cores // threads,
    at most one per ``WORKER_MEMORY_BYTES`` of RAM and one per sequence. When workers x threads fit the
    cores, worker ``i`` is pinned to its own ``threads`` cores.
    """
    cores = tuple(sorted(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else tuple(range(_cpus()))
    threads = max(1, threads_per_worker or 1)
    if workers is None:
        workers = max(1, min(len(cores) // threads, _total_memory() // WORKER_MEMORY_BYTES or 1))
        if n_sequences:
            workers = min(workers, n_sequences)
    workers = max(1, workers)
    pinning = None
    if workers * threads <= len(cores):
        pinning = tuple(cores[i * threads : (i + 1) * threads] for i in range(workers))
    return ClusterPlan(workers, threads, cores, pinning)


def _cpus() -> int:
    return os.cpu_count() or 1


def _total_memory() -> int:
    try:
        import psutil

        return int(psutil.virtual_memory().total)
    except ImportError:  # psutil comes with distributed; this is only for a bare plan
        return WORKER_MEMORY_BYTES * _cpus()


@contextlib.contextmanager
def _engine(scheduler: str | None, plan: ClusterPlan | None) -> Iterator[Any]:
    """A ``distributed.Client``: connected to ``scheduler``, or to a fresh loopback ``LocalCluster``."""
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError:
        raise ReconError(_INSTALL_HINT) from None
    with _quiet_dask_logs():
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout="30s")
            except (OSError, TimeoutError) as exc:
                raise ReconError(f"cannot reach the Dask scheduler at {scheduler}: {_one_line(exc)}") from None
            with client:
                yield client
            return
        assert plan is not None
        env = {var: str(plan.threads_per_worker) for var in THREAD_ENV_VARS}
        pre_spawn = {"distributed.nanny.pre-spawn-environ": {"MALLOC_TRIM_THRESHOLD_": 65536, **env}}
        with _environ(env), dask.config.set(pre_spawn):  # OMP & co. must be set before a worker imports numpy
            cluster = LocalCluster(
                n_workers=plan.workers,
                threads_per_worker=1,  # one sequence at a time per process; its compute threads are `env`
                processes=True,
                host="127.0.0.1",
                dashboard_address=None,
                env=env,
            )
        with cluster, Client(cluster) as client:
            client.register_plugin(_fast_exit_plugin())
            yield client


def _fast_exit_plugin() -> Any:
    """A worker plugin that ends a closing local worker with ``os._exit(0)``.

    Every result is on disk (written atomically) before the cluster closes, and the interpreter teardown of
    a worker that loaded torch and Open3D takes 2-4 s on two busy cores, past the nanny's 4 s grace period,
    for nothing. Only for the local cluster's own workers; never registered on an existing cluster.
    """
    from distributed import WorkerPlugin

    class FastExit(WorkerPlugin):
        name = "recon-batch-fast-exit"

        def teardown(self, worker: Any) -> None:
            logging.shutdown()
            os._exit(0)

    return FastExit()


@contextlib.contextmanager
def _quiet_dask_logs() -> Iterator[None]:
    """Dask's own INFO chatter (scheduler start, workers joining and leaving) only when recon logs at DEBUG."""
    names = ("distributed", "dask")
    saved = {name: logging.getLogger(name).level for name in names}
    if not logger.isEnabledFor(logging.DEBUG):
        for name in names:
            logging.getLogger(name).setLevel(max(saved[name], logging.WARNING))
    try:
        yield
    finally:
        for name, level in saved.items():
            logging.getLogger(name).setLevel(level)


@contextlib.contextmanager
def _environ(values: Mapping[str, str]) -> Iterator[None]:
    """Set environment variables for the duration (the nanny reads them when it is created)."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def _run_jobs(client: Any, jobs: list[_Job], retries: int, on_result: Callable[[SequenceResult], None]) -> None:
    """Submit ``jobs``, retry failed attempts up to ``retries`` times, report each final result."""
    from distributed import as_completed

    pending: dict[str, _Job] = {}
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


def _submit(client: Any, job: _Job, pending: dict[str, _Job]) -> Any:
    key = f"recon-batch-{job.name}-{uuid.uuid4().hex[:8]}-try{job.attempt}"
    pending[key] = job
    return client.submit(_execute, job, key=key, pure=False)


def _outcome(future: Any, job: _Job) -> SequenceResult:
    """The ``SequenceResult`` of one finished attempt (a worker death arrives as an exception here)."""
    from distributed import KilledWorker

    try:
        data = future.result()
    except KilledWorker:
        error = "KilledWorker: the sequence's worker process died every time it ran (crash or out of memory)"
        logger.warning("%s: %s", job.name, error)
        with contextlib.suppress(OSError):
            _write_json(Path(job.run_dir) / ERROR_NAME, {"name": job.name, "status": "failed", "error": error})
        return SequenceResult(job.name, "failed", job.path, error=error, attempts=job.attempt, retryable=False)
    except Exception as exc:  # the task could not run at all (lost scheduler, unpicklable result)
        logger.warning("%s: %s", job.name, _one_line(exc))
        return SequenceResult(job.name, "failed", job.path, error=_one_line(exc), attempts=job.attempt)
    return _result_from(data, job)


def _result_from(data: Mapping[str, Any], job: _Job, cached: bool = False) -> SequenceResult:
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


# ------------------------------------------------------------------------------------------------ batch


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

        with _engine(scheduler, plan) as client:
            _run_jobs(client, jobs, max(0, retries), on_result)
    rows = [results[s.name] for s in spec.sequences]
    summary = BatchSummary(out_dir, rows, time.perf_counter() - start, engine)
    write_summaries(summary)
    return summary


def _prepare(spec: BatchSpec, out_dir: Path, results: dict[str, SequenceResult]) -> list[_Job]:
    """Jobs for the sequences left to run; complete ones and config errors go straight into ``results``."""
    jobs = []
    for sequence in spec.sequences:
        files, overrides = spec.sequence_config(sequence)
        job = _Job(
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
            results[job.name] = SequenceResult(job.name, "failed", job.path, error=_one_line(exc), attempts=0)
            continue
        done = read_result(Path(job.run_dir), job.fingerprint)
        if done is not None:
            logger.info("%s: complete from an earlier run, skipped", job.name)
            results[job.name] = _result_from(done, job, cached=True)
            continue
        try:
            Path(job.run_dir).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            results[job.name] = SequenceResult(job.name, "failed", job.path, error=_one_line(exc), attempts=0)
            continue
        jobs.append(job)
    return jobs


def _fingerprint(job: _Job) -> str:
    """Hash of the sequence path and its resolved config (raises ConfigError for a bad config)."""
    from recon.config import config_dict, load_config

    config = config_dict(load_config([Path(f) for f in job.config_files], list(job.overrides)))
    text = json.dumps({"path": job.path, "config": config}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def _report_progress(progress: Progress | None, results: Mapping[str, SequenceResult], total: int) -> None:
    if progress is not None:
        progress(len(results), total)


# ------------------------------------------------------------------------------------------------ summary


def write_summaries(summary: BatchSummary) -> dict[str, Path]:
    """``summary.csv``, ``summary.json`` (``{"sequences": [...], "totals": {...}}``) and ``summary.md``."""
    rows = [s.row() for s in summary.sequences]
    totals = summary.totals()
    paths = summary.paths
    _write_json(paths["json"], {"sequences": rows, "totals": totals})
    _write_text(paths["csv"], _csv(rows))
    _write_text(paths["md"], _markdown(rows, totals))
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


def _write_json(path: Path, data: Any) -> None:
    from recon.io.report import write_json

    write_json(path, data)


def _write_text(path: Path, text: str) -> None:
    from recon.io.atomic import atomic_write_text

    atomic_write_text(path, text)
