"""The export stage of ``recon run``: the final files of a run, written through ``recon.io``'s atomic writers.

``export_results`` is the stage: the main segment's trajectory scored against ground truth
(``evaluate_trajectory``, pure), its files written (``export_run``: mesh.ply (+ mesh.glb / mesh.obj on
request), trajectory.tum / .kitti / .log, posegraph.g2o, trajectory.png; results.mcap on request) and the
depth check (``depth_check``). The report is ``recon.stages.export.report``'s.

Trajectories hold the frames of the reconstructed (main) segment, ``T_world_cam`` camera-to-world in metres,
the world frame being the first keyframe's camera. posegraph.g2o holds that segment's keyframes (vertex ids
= frame indices) with their optimised poses and every edge the solution used (``pose_graph``); its
information matrices are converted to g2o's / GTSAM's convention (perturbation on the right of the
measurement).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from recon.config import ExportConfig
from recon.evaluate import AteResult, ate, rpe, trajectory_depth_scale
from recon.io.formats.mesh import write_mesh
from recon.io.formats.trajectory import PoseGraph, write_g2o, write_kitti, write_log, write_tum
from recon.stages.export.html import write_trajectory_plot
from recon.stages.optimize.posegraph import information_left_to_right
from recon.types import Edge, Mesh, Sequence, Trajectory

if TYPE_CHECKING:
    from recon.stages.loops import LoopsResult
    from recon.stages.optimize import OptimizeResult
    from recon.stages.register import RegisterResult

__all__ = ["Evaluation", "depth_check", "evaluate_trajectory", "export_results", "export_run", "pose_graph"]

logger = logging.getLogger(__name__)


@dataclass
class Evaluation:
    """ATE (metres, SE(3)-aligned) and RPE (translation metres, rotation degrees) against ground truth."""

    ate: AteResult
    metrics: dict[str, Any]


def evaluate_trajectory(ground_truth: Trajectory | None, estimate: Trajectory, rpe_delta: int = 1) -> Evaluation | None:
    """ATE / RPE of ``estimate`` against ``ground_truth`` (matched by timestamp), or None without ground truth."""
    if ground_truth is None or len(ground_truth) == 0 or len(estimate) == 0:
        return None
    try:
        a = ate(ground_truth, estimate)
    except ValueError as exc:  # no timestamps in common
        logger.warning("no ATE: %s", exc)
        return None
    metrics: dict[str, Any] = {
        "ate": {"rmse_m": a.rmse, "mean_m": a.mean, "median_m": a.median, "max_m": a.max, "matched": a.matched}
    }
    try:
        r = rpe(ground_truth, estimate, delta=rpe_delta)
        metrics["rpe"] = {
            "delta_frames": rpe_delta,
            "trans_rmse_m": r.trans_rmse,
            "trans_median_m": r.trans_median,
            "rot_rmse_deg": r.rot_rmse,
            "rot_median_deg": r.rot_median,
            "pairs": r.count,
        }
    except ValueError as exc:  # fewer matched poses than the step
        logger.info("no RPE: %s", exc)
    return Evaluation(a, metrics)


def depth_check(sequence: Sequence, estimate: Trajectory, gap: int = 5, pairs: int = 20) -> dict[str, Any]:
    """Which scale of the estimate's translations (and of the ground truth's, where there is one) the sequence's
    own depth agrees with best (``recon.evaluate.trajectory_depth_scale`` over ``pairs`` frame pairs ``gap``
    apart, every 8th pixel): about 1 for a trajectory with the depth's metric scale. Needs no ground truth; a
    scale far from 1 means a trajectory too short (> 1) or too long (< 1) for the depth. A trajectory without a
    readable pair of frames is left out. Each frame is decoded once for both."""
    cached = dataclasses.replace(sequence, load=functools.lru_cache(maxsize=2 * pairs)(sequence.load))
    out: dict[str, Any] = {"gap_frames": gap}
    for name, trajectory in (("estimate", estimate), ("ground_truth", sequence.ground_truth)):
        if trajectory is None:
            continue
        try:
            out[f"{name}_scale"] = trajectory_depth_scale(cached, trajectory, gap, pairs, stride=8).scale
        except ValueError as exc:  # no readable pair of frames with poses
            logger.info("depth check of the %s left out: %s", name, exc)
    return out


def export_run(
    out_dir: Path,
    mesh: Mesh,
    trajectory: Trajectory,
    frame_ids: np.ndarray,
    graph: PoseGraph,
    config: ExportConfig,
    ground_truth: Trajectory | None = None,
    evaluation: Evaluation | None = None,
    loops: list[tuple[int, int]] | None = None,
    title: str = "",
) -> list[Path]:
    """Write the run's final files into ``out_dir``; returns their paths.

    trajectory: (M poses) of the reconstructed frames, ``frame_ids`` (M,) their ids for the .log.
    graph: vertices and edges in recon's information convention (left perturbation; converted here).
    loops: (a, b) index pairs into ``trajectory`` drawn on the plot. ValueError for an empty mesh.
    """
    paths = {name: out_dir / name for name in ("mesh.ply", "trajectory.tum", "trajectory.kitti", "trajectory.log")}
    write_mesh(paths["mesh.ply"], mesh.vertices, mesh.triangles, mesh.colors)
    for suffix, wanted in ((".glb", config.glb), (".obj", config.obj)):
        if wanted:
            paths[f"mesh{suffix}"] = out_dir / f"mesh{suffix}"
            write_mesh(paths[f"mesh{suffix}"], mesh.vertices, mesh.triangles, mesh.colors)
    write_tum(paths["trajectory.tum"], trajectory)
    write_kitti(paths["trajectory.kitti"], trajectory)
    write_log(paths["trajectory.log"], trajectory, frame_ids=frame_ids)
    paths["posegraph.g2o"] = out_dir / "posegraph.g2o"
    write_g2o(paths["posegraph.g2o"], _g2o_convention(graph))
    if config.plot:
        paths["trajectory.png"] = out_dir / "trajectory.png"
        a = evaluation.ate if evaluation is not None else None
        write_trajectory_plot(
            paths["trajectory.png"],
            trajectory,
            ground_truth,
            a.errors if a is not None else None,
            error_index=a.est_index if a is not None else None,
            alignment=a.alignment if a is not None else None,
            loops=loops or [],
            title=title,
        )
    return list(paths.values())


def _g2o_convention(graph: PoseGraph) -> PoseGraph:
    """The graph with each edge's information converted from a left to a right perturbation (g2o, GTSAM)."""
    edges = [Edge(e.i, e.j, e.T_i_j, information_left_to_right(e.information, e.T_i_j)) for e in graph.edges]
    return PoseGraph(graph.ids, graph.poses, edges, list(graph.fixed))


def export_results(
    out_dir: Path,
    sequence: Sequence,
    mesh: Mesh,
    register: RegisterResult,
    loops: LoopsResult,
    optimized: OptimizeResult,
    config: ExportConfig,
) -> dict[str, Any]:
    """The export stage: write the main segment's files into ``out_dir``; returns the stage's result.

    Result: ``files`` (names in ``out_dir``), ``metrics`` (``Evaluation.metrics``; empty without ground
    truth) and ``depth_check``.
    """
    frames = optimized.main_frames
    trajectory = Trajectory(sequence.timestamps[frames], optimized.frame_poses[frames])
    evaluation = evaluate_trajectory(sequence.ground_truth, trajectory, config.rpe_delta)
    graph, loop_pairs = pose_graph(register, loops, optimized, frames)
    ids = np.asarray(sequence.frame_ids)[frames]
    paths = export_run(
        out_dir,
        mesh,
        trajectory,
        ids,
        graph,
        config,
        sequence.ground_truth,
        evaluation,
        loops=loop_pairs,
        title=sequence.name,
    )
    if config.mcap:
        from recon.stages.export.mcap import MCAP_NAME, export_sequence_mcap  # the mcap package is optional

        mesh_arrays = (mesh.vertices, mesh.triangles, mesh.colors)
        every = config.mcap_image_every
        paths.append(export_sequence_mcap(out_dir / MCAP_NAME, sequence, trajectory, frames, mesh_arrays, ids, every))
    return {
        "files": [p.name for p in paths],
        "metrics": evaluation.metrics if evaluation else {},
        "depth_check": depth_check(sequence, trajectory),
    }


def pose_graph(
    register: RegisterResult, loops: LoopsResult, optimized: OptimizeResult, frames: np.ndarray
) -> tuple[PoseGraph, list[tuple[int, int]]]:
    """The main segment's keyframes and used edges (vertex ids = frame indices), and the kept loops as
    index pairs into ``frames`` (M,), the sequence indices of the exported trajectory."""
    pos = register.segment_keyframes(optimized.main_segment)
    ids = register.keyframes[pos]
    members = set(int(f) for f in ids)
    verdict = {
        (r["i"], r["j"]): r["accepted"] for r in optimized.loops + optimized.skip if r.get("stage") == "optimize"
    }
    edges = [
        Edge(e.i, e.j, e.T_i_j, e.information)
        for e in register.edges
        if e.i in members and e.j in members and (e.kind != "skip" or verdict.get((e.i, e.j), False))
    ]
    kept = [e for e in loops.accepted if e.i in members and e.j in members and verdict.get((e.i, e.j), False)]
    edges += [Edge(e.i, e.j, e.T_i_j, e.information) for e in kept]
    index = {int(f): k for k, f in enumerate(frames)}
    graph = PoseGraph(ids, optimized.keyframe_poses[pos], edges, fixed=[int(ids[0])])
    return graph, [(index[e.i], index[e.j]) for e in kept]
