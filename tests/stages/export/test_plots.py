"""The report's plots: each is a PNG that decodes, draws something, and copes with missing parts."""

from __future__ import annotations

import cv2
import numpy as np

from recon.stages.export import plots
from recon.types import Edge


def decode(png: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None, "not a PNG"
    assert image.shape[0] > 100 and image.shape[1] > 500
    return image


def coloured(image: np.ndarray, bgr: tuple[int, int, int], tol: int = 40) -> float:
    """Share of pixels within ``tol`` of a colour (BGR)."""
    return float((np.abs(image.astype(int) - bgr).max(axis=2) < tol).mean())


ORANGE, RED, GREEN = (14, 127, 255), (40, 39, 214), (44, 160, 44)  # tab:orange, tab:red, tab:green in BGR
ORANGE_SPAN = tuple(round(0.3 * c + 0.7 * 255) for c in ORANGE)  # at alpha 0.3 on white


def edge(i: int, j: int, kind: str = "odometry", refined: bool = True, overlap: float = 0.9) -> Edge:
    return Edge(i, j, np.eye(4), kind=kind, refined=refined, overlap=overlap, residual=0.004)


def test_ate_over_time_switches_to_millimetres_for_small_errors() -> None:
    assert decode(plots.ate_over_time(np.linspace(0, 2, 50), np.full(50, 0.002))).std() > 5
    assert decode(plots.ate_over_time(np.linspace(0, 2, 50), np.linspace(0, 0.2, 50))).std() > 5
    assert decode(plots.ate_over_time(np.zeros(0), np.zeros(0))).std() > 1  # axes only


def test_edge_quality_marks_bridges_and_failures() -> None:
    edges = [edge(k * 5, k * 5 + 5) for k in range(10)] + [edge(k * 5, k * 5 + 10, "skip", False) for k in range(9)]
    plain = decode(plots.edge_quality(edges, [], 60))
    edges.append(edge(50, 55, "bridge", False, 0.0))
    failures = [
        {"kind": "odometry_pair", "frames": [50, 55], "reason": "no pose"},
        {"kind": "tracking_lost", "frames": [55, 56], "reason": "lost"},
        {"kind": "no_depth", "frames": [57, 58], "count": 2, "reason": "too few valid depth pixels"},
    ]
    marked = decode(plots.edge_quality(edges, failures, 60))
    assert coloured(plain, ORANGE_SPAN, 10) < 0.001 < coloured(marked, ORANGE_SPAN, 10)  # the bridged span
    assert coloured(marked, RED) > coloured(plain, RED)  # the failed pair and the lost tracking


def test_pose_graph_draws_kept_and_rejected_loops() -> None:
    phi = np.linspace(0, 2 * np.pi, 30, endpoint=False)
    keyframes = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    links = [plots.GraphLink(keyframes[k], keyframes[k + 1], "odometry") for k in range(29)]
    plain = decode(plots.pose_graph(keyframes, links))
    links += [plots.GraphLink(keyframes[0], keyframes[15], "loop")]
    links += [plots.GraphLink(keyframes[3], keyframes[22], "rejected")]
    image = decode(plots.pose_graph(keyframes, links))
    assert coloured(image, GREEN) > coloured(plain, GREEN) + 0.0005  # a line across the circle
    assert coloured(image, RED) > coloured(plain, RED) + 0.0001  # dotted
    assert decode(plots.pose_graph(np.zeros((0, 2)), [])).std() > 1


def test_depth_scale_and_timings() -> None:
    assert decode(plots.depth_scale({"gap_frames": 5, "estimate_scale": 1.02, "ground_truth_scale": 0.99})).std() > 5
    assert decode(plots.depth_scale({"estimate_scale": 0.7})).std() > 5  # far off: the axis widens
    timings = {"train": 30.0, "register": 4.0, "loops": 0.01, "optimize": 0.02, "fuse": 2.0, "export": 0.5}
    assert decode(plots.stage_timings(timings)).std() > 5
