"""Sizing the local Dask cluster: workers x threads fill the usable cores, pinned when they fit."""

from __future__ import annotations

import os

from recon.batch.cluster import plan_local_cluster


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
