"""Many sequences on Dask: ``recon run``'s pipeline once per sequence into ``OUT/<name>/``, isolated, retried and
resumable. ``spec`` says which sequences and their config, ``engine`` runs them (``run_batch``) on the cluster of
``cluster``, each as a ``job`` on a worker, and ``summary`` reads the result markers and writes
``OUT/summary.{csv,json,md}``. Dask is the ``batch`` extra (``pip install 'recon[batch]'``), imported only when a
batch runs. The public names are re-exported here.
"""

from recon.batch.cluster import ClusterPlan, plan_local_cluster
from recon.batch.engine import run_batch
from recon.batch.spec import BatchSpec, SequenceSpec, load_spec
from recon.batch.summary import BatchSummary, SequenceResult, read_result, report_metrics, write_summaries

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
