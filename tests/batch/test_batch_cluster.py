"""The local Dask cluster: workers x threads fill the usable cores, pinned when they fit; the workers' environment."""

from __future__ import annotations

import os

from recon.batch.cluster import dask_client, plan_local_cluster


def test_plan_local_cluster_fills_the_cores_without_oversubscribing() -> None:
    cores = len(os.sched_getaffinity(0))
    plan = plan_local_cluster()
    assert plan.threads_per_worker == 1
    assert 1 <= plan.workers * plan.threads_per_worker <= cores
    assert plan.pinning is not None
    pinned = [c for cs in plan.pinning for c in cs]
    assert len(pinned) == len(set(pinned)) == plan.workers  # disjoint, one core each
    assert plan_local_cluster(n_sequences=1).workers == 1
    over = plan_local_cluster(workers=cores + 1)
    assert over.workers == cores + 1 and over.pinning is None


def test_local_workers_get_the_thread_limits_and_keep_the_adaptive_malloc() -> None:
    """Dask's default MALLOC_TRIM_THRESHOLD_ made every sequence 1.7-1.9x slower: recon's workers run without it."""
    plan = plan_local_cluster(workers=1)
    with dask_client(None, plan) as client:
        seen = client.run(lambda: (os.environ.get("MALLOC_TRIM_THRESHOLD_"), os.environ.get("OMP_NUM_THREADS")))
    assert list(seen.values()) == [(None, str(plan.threads_per_worker))]
