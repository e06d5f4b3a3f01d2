"""The report page's pictures, made from the stage results: the mesh seen from a few viewpoints (``views``)
and the plots (``plots``), each a ``recon.stages.export.html.Picture`` with a caption and a line on how to
read it.

A picture that cannot be made is logged and left out: it never fails a finished reconstruction. Each one's
time goes to the log (DEBUG).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from recon.stages.export import plots
from recon.stages.export.files import evaluate_trajectory
from recon.stages.export.html import Picture
from recon.stages.export.views import VIEWS, ViewFrame, encode_png, render_views
from recon.types import Trajectory

if TYPE_CHECKING:
    from recon.stages.optimize import OptimizeResult
    from recon.stages.prepare import PreparedSequence
    from recon.stages.register import RegisterResult

__all__ = ["report_pictures"]

logger = logging.getLogger(__name__)


def report_pictures(
    prepared: PreparedSequence, results: Mapping[str, Any], report: Mapping[str, Any]
) -> tuple[list[Picture], list[Picture]]:
    """(mesh views, plots) for the page of ``report`` (``build_report``'s dict of the same ``results``)."""
    optimized: OptimizeResult = results["optimize"]
    frames = optimized.main_frames
    frame = ViewFrame.from_poses(optimized.frame_poses[frames])
    mesh, _ = results["fuse"]
    views = _timed("mesh views", lambda: _mesh_views(mesh, frame)) or []
    makers: list[tuple[str, Callable[[], Picture | None]]] = [
        ("ATE over time", lambda: _ate_plot(prepared, optimized)),
        ("edge quality", lambda: _edge_plot(prepared, results["register"])),
        ("pose graph", lambda: _graph_plot(frame, results["register"], optimized)),
        ("depth check", lambda: _depth_plot(report)),
        ("stage timings", lambda: _timings_plot(report)),
    ]
    made = [_timed(name, make) for name, make in makers]
    return views, [p for p in made if p is not None]


def _timed(name: str, make: Callable[[], Any]) -> Any:
    """``make()``, its time logged; None (and a warning) when it raises."""
    start = time.perf_counter()
    try:
        out = make()
    except Exception as exc:  # a picture must never fail a finished run
        logger.warning("report: no %s picture: %s: %s", name, type(exc).__name__, exc)
        logger.debug("report: %s picture failed", name, exc_info=True)
        return None
    logger.debug("report: %s picture in %.2f s", name, time.perf_counter() - start)
    return out


def _mesh_views(mesh: Any, frame: ViewFrame) -> list[Picture]:
    images = render_views(mesh, frame)
    captions = {view.name: view.caption for view in VIEWS}
    return [Picture(captions[name], encode_png(image)) for name, image in images.items()]


def _ate_plot(prepared: PreparedSequence, optimized: OptimizeResult) -> Picture | None:
    seq = prepared.sequence
    frames = optimized.main_frames
    evaluation = evaluate_trajectory(
        seq.ground_truth, Trajectory(seq.timestamps[frames], optimized.frame_poses[frames])
    )
    if evaluation is None:
        return None
    a = evaluation.ate
    return Picture(
        "Trajectory error over time",
        plots.ate_over_time(seq.timestamps[frames][a.est_index], a.errors),
        "The distance between each estimated camera position and the ground truth, once the two trajectories "
        "are aligned (ATE). A rise shows where the estimate drifted; a drop, where a loop closure pulled it back.",
    )


def _edge_plot(prepared: PreparedSequence, register: RegisterResult) -> Picture:
    return Picture(
        "How well each keyframe link fits",
        plots.edge_quality(register.edges, register.failures, len(prepared.sequence)),
        "Each link between two keyframes, at its later frame. Top: the share of the later frame's depth that "
        "agrees with the earlier one under the measured motion (1: all of it). Bottom: their median "
        "disagreement. Orange: motion that could not be measured and was guessed (bridged); red: failures.",
    )


def _graph_plot(frame: ViewFrame, register: RegisterResult, optimized: OptimizeResult) -> Picture | None:
    pos = register.segment_keyframes(optimized.main_segment)
    if len(pos) == 0:
        return None
    ids = register.keyframes[pos]
    where = dict(zip(ids.tolist(), frame.horizontal(optimized.keyframe_poses[pos][:, :3, 3]), strict=True))
    skip_kept = {(r["i"], r["j"]): r["accepted"] for r in optimized.skip if r.get("stage") == "optimize"}
    links = [
        plots.GraphLink(where[e.i], where[e.j], e.kind)
        for e in register.edges
        if e.i in where and e.j in where and (e.kind != "skip" or skip_kept.get((e.i, e.j), False))
    ]
    in_main = optimized.frame_segment == optimized.main_segment
    for row in optimized.loops:
        i, j = int(row["i"]), int(row["j"])
        if in_main[i] and in_main[j]:
            a, b = frame.horizontal(optimized.frame_poses[[i, j], :3, 3])
            links.append(plots.GraphLink(a, b, "loop" if row["accepted"] else "rejected"))
    kept, rejected = (sum(link.kind == kind for link in links) for kind in ("loop", "rejected"))
    return Picture(
        "The pose graph from above",
        plots.pose_graph(np.array(list(where.values())), links),
        f"The reconstructed keyframes and the links between them, after optimisation, with the loop closures: "
        f"{kept} kept (green), {rejected} rejected (red, dotted). North is where the first camera looked.",
    )


def _depth_plot(report: Mapping[str, Any]) -> Picture | None:
    check = report.get("depth_check", {})
    if check.get("estimate_scale") is None:
        return None
    return Picture(
        "Scale check against the depth",
        plots.depth_scale(check),
        f"Which scale of the trajectory's moves makes depth images {check.get('gap_frames', 5)} frames apart "
        "agree best, needing no ground truth. Near 1 (the green band): the trajectory has the depth's metric "
        "scale; above 1 it is too short, below 1 too long.",
    )


def _timings_plot(report: Mapping[str, Any]) -> Picture | None:
    timings = report.get("timings", {})
    if not timings:
        return None
    return Picture(
        "Time per stage",
        plots.stage_timings(timings),
        "Compute time of each stage; a stage loaded from an earlier run shows the time it took then.",
    )
