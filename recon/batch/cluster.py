"""Where a batch runs: the local Dask cluster's sizing and the ``distributed.Client`` a batch submits to.

By default a ``LocalCluster`` on 127.0.0.1 without a dashboard, sized by ``plan_local_cluster``: one sequence
at a time per worker process, ``threads_per_worker`` compute threads each (torch, BLAS, OpenCV, Open3D's TBB),
and workers x threads = the usable cores. With ``scheduler="tcp://HOST:PORT"`` the same jobs go to an existing
Dask cluster instead. Dask is the ``batch`` extra (``pip install 'recon[batch]'``) and is imported only when a
batch runs.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from recon.batch.job import THREAD_ENV_VARS
from recon.batch.summary import one_line
from recon.errors import ReconError

__all__ = ["ClusterPlan", "dask_client", "plan_local_cluster"]

logger = logging.getLogger(__name__)

WORKER_MEMORY_BYTES = 2 << 30
"""Memory budgeted per local worker when sizing the cluster (a pipeline run on these inputs peaks well below)."""
_INSTALL_HINT = "recon batch needs Dask distributed: pip install 'recon[batch]'"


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
def dask_client(scheduler: str | None, plan: ClusterPlan | None) -> Iterator[Any]:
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
                raise ReconError(f"cannot reach the Dask scheduler at {scheduler}: {one_line(exc)}") from None
            with client:
                yield client
            return
        assert plan is not None
        env = {var: str(plan.threads_per_worker) for var in THREAD_ENV_VARS}
        # Replaces Dask's own pre-spawn environment, whose MALLOC_TRIM_THRESHOLD_ (65536) turns off glibc's adaptive
        # mmap threshold: every temporary over 128 KiB then costs fresh pages, and a sequence took 1.7-1.9x as long.
        pre_spawn = {"distributed.nanny.pre-spawn-environ": env}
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
