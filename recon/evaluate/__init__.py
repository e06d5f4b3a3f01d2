"""Metrics, numpy and scipy only (no file IO): trajectory metrics (association, Umeyama, ATE, RPE, view
alignment) in ``trajectory``, the depth-consistent scale check in ``depth_scale``, the paper's pairwise
registration metrics in ``pairs`` and mesh accuracy / completeness in ``mesh``. The names callers use are
re-exported here.
"""

from recon.evaluate.depth_scale import DepthScaleResult, depth_consistent_scale, trajectory_depth_scale
from recon.evaluate.mesh import mesh_accuracy_completeness
from recon.evaluate.pairs import (
    chamfer_error_cm,
    format_table,
    pairwise_summary,
    rotation_error_deg,
    translation_error_cm,
)
from recon.evaluate.trajectory import AteResult, RpeResult, associate, ate, rpe, umeyama_alignment, view_alignment

__all__ = [
    "AteResult",
    "DepthScaleResult",
    "RpeResult",
    "associate",
    "ate",
    "chamfer_error_cm",
    "depth_consistent_scale",
    "format_table",
    "mesh_accuracy_completeness",
    "pairwise_summary",
    "rotation_error_deg",
    "rpe",
    "translation_error_cm",
    "trajectory_depth_scale",
    "umeyama_alignment",
    "view_alignment",
]
