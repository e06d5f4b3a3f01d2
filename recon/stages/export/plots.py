"""The report's plots, each a PNG (bytes) drawn with matplotlib's Agg canvas (no display, no pyplot state).

- ``ate_over_time``: the per-pose trajectory error against ground truth along the sequence.
- ``edge_quality``: each keyframe link along the sequence: its depth agreement and residual, refined or not,
  and where motion was guessed (bridged), pairs failed or tracking was lost.
- ``pose_graph``: the keyframes and links from above, with the loop closures kept and rejected.
- ``depth_scale``: the depth check's scale of the estimate (and of the ground truth) against 1.
- ``stage_timings``: seconds per stage, as bars.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from recon.stages.export.verdict import SCALE_CAUTION
from recon.types import Edge

__all__ = ["GraphLink", "ate_over_time", "depth_scale", "edge_quality", "pose_graph", "stage_timings"]

_WIDTH = 7.2  # inches; at 110 dpi about 800 pixels, the page's column
_DPI = 110
_KIND_STYLE = {
    "odometry": {"color": "tab:blue", "marker": "o", "label": "to the next keyframe"},
    "skip": {"color": "tab:purple", "marker": "^", "label": "to the keyframe after"},
}


def _figure(height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(_WIDTH, height), dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _png(fig: Any) -> bytes:
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.getvalue()


def ate_over_time(times: np.ndarray, errors: np.ndarray) -> bytes:
    """times: (N,) seconds of the matched poses; errors: (N,) their ATE errors, metres (shown in mm below 1 cm
    at worst, else in cm)."""
    fig = _figure(2.8)
    ax = fig.add_subplot(1, 1, 1)
    t = np.asarray(times, dtype=np.float64) - (times[0] if len(times) else 0.0)
    errors = np.asarray(errors, dtype=np.float64)
    unit, factor = ("mm", 1000.0) if len(errors) and errors.max() < 0.01 else ("cm", 100.0)
    shown = errors * factor
    ax.plot(t, shown, color="tab:blue", linewidth=1.2, label="error of each pose")
    if len(shown):
        rmse = float(np.sqrt(np.mean(shown**2)))
        ax.axhline(rmse, color="tab:red", linestyle="--", linewidth=1.0, label=f"RMSE {rmse:.2f} {unit}")
    ax.set_xlabel("time since the first frame [s]")
    ax.set_ylabel(f"error [{unit}]")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, linewidth=0.4, alpha=0.5)
    ax.legend(loc="upper left", fontsize="small")
    return _png(fig)


def edge_quality(edges: Sequence[Edge], failures: Sequence[Mapping[str, Any]], frames: int) -> bytes:
    """edges: the register stage's keyframe links (frame indices i < j); failures: its report entries
    (``kind``, ``frames`` [first, last]); frames: the sequence's frame count (the x axis)."""
    fig = _figure(4.2)
    top, bottom = fig.add_subplot(2, 1, 1), None
    bottom = fig.add_subplot(2, 1, 2, sharex=top)
    _shade_events(top, bottom, edges, failures)
    for kind, style in _KIND_STYLE.items():
        chosen = [e for e in edges if e.kind == kind]
        if not chosen:
            continue
        x = np.array([e.j for e in chosen], dtype=np.float64)
        overlap = np.array([e.overlap for e in chosen])
        residual = np.array([e.residual for e in chosen]) * 1000.0
        refined = np.array([e.refined for e in chosen])
        for mask, fill, suffix in ((refined, style["color"], ", refined"), (~refined, "none", ", not refined")):
            if mask.any():
                kw = {"marker": style["marker"], "s": 16, "edgecolors": style["color"], "facecolors": fill}
                top.scatter(x[mask], overlap[mask], label=style["label"] + suffix, **kw)
                bottom.scatter(x[mask], residual[mask], **kw)
    top.set_ylabel("depth agreement")
    top.set_ylim(-0.03, 1.03)
    bottom.set_ylabel("residual [mm]")
    bottom.set_ylim(bottom=0.0)
    bottom.set_xlabel("frame (each link drawn at its later keyframe)")
    bottom.set_xlim(-0.5, max(frames - 0.5, 0.5))
    for ax in (top, bottom):
        ax.grid(True, linewidth=0.4, alpha=0.5)
    if top.get_legend_handles_labels()[0]:
        top.legend(loc="lower left", fontsize="x-small", ncol=3)
    return _png(fig)


def _shade_events(top: Any, bottom: Any, edges: Sequence[Edge], failures: Sequence[Mapping[str, Any]]) -> None:
    """Bridged links as orange spans, failed pairs as red marks, lost tracking as red lines, frames without
    usable depth (or unreadable) as grey spans; each labelled once."""
    labelled: set[str] = set()

    def label(text: str) -> str | None:
        if text in labelled:
            return None
        labelled.add(text)
        return text

    for e in edges:
        if e.kind == "bridge":
            for ax in (top, bottom):
                ax.axvspan(e.i, e.j, color="tab:orange", alpha=0.3, linewidth=0, label=label("guessed (bridged)"))
    for f in failures:
        first, last = (list(f.get("frames", [0, 0])) + [0, 0])[:2]
        kind = str(f.get("kind", ""))
        if kind.endswith("_pair"):
            top.plot([last], [0.0], marker="x", color="tab:red", linestyle="none", label=label("pair failed"))
        elif kind == "tracking_lost":
            for ax in (top, bottom):
                ax.axvline(last, color="tab:red", linewidth=1.2, label=label("tracking lost"))
        elif kind in ("no_depth", "unreadable"):
            for ax in (top, bottom):
                ax.axvspan(first - 0.5, last + 0.5, color="0.5", alpha=0.3, linewidth=0, label=label("no usable depth"))


@dataclass(frozen=True)
class GraphLink:
    """A link of the pose-graph plot between two (2,) top-view positions, metres: ``kind`` is odometry, skip,
    bridge, loop (kept) or rejected (a loop closure the check or the solver turned down)."""

    a: np.ndarray
    b: np.ndarray
    kind: str


_LINK_STYLE = {
    "skip": {"color": "0.7", "linewidth": 0.6, "label": "link to the keyframe after", "zorder": 1},
    "odometry": {"color": "tab:blue", "linewidth": 1.2, "label": "link to the next keyframe", "zorder": 2},
    "bridge": {"color": "tab:orange", "linewidth": 1.6, "linestyle": "--", "label": "guessed (bridged)", "zorder": 3},
    "rejected": {"color": "tab:red", "linewidth": 1.2, "linestyle": (0, (2, 2)), "label": "loop rejected", "zorder": 3},
    "loop": {"color": "tab:green", "linewidth": 1.2, "label": "loop kept", "zorder": 4},
}


def pose_graph(keyframes: np.ndarray, links: Sequence[GraphLink]) -> bytes:
    """keyframes: (K, 2) top-view positions (east, north), metres, in order; links between positions."""
    fig = _figure(5.0)
    ax = fig.add_subplot(1, 1, 1)
    for kind, style in _LINK_STYLE.items():
        chosen = [link for link in links if link.kind == kind]
        if not chosen:
            continue
        segments = np.full((3 * len(chosen), 2), np.nan)
        segments[0::3] = [link.a for link in chosen]
        segments[1::3] = [link.b for link in chosen]
        ax.plot(segments[:, 0], segments[:, 1], **style)
    if len(keyframes):
        ax.scatter(keyframes[:, 0], keyframes[:, 1], s=9, color="0.15", zorder=5, label="keyframe")
        ax.plot(keyframes[:1, 0], keyframes[:1, 1], "o", color="tab:green", markersize=8, zorder=6, label="start")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m] (the first camera looks north)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.4, alpha=0.5)
    if links or len(keyframes):
        ax.legend(loc="best", fontsize="x-small")
    return _png(fig)


def depth_scale(check: Mapping[str, Any]) -> bytes:
    """The depth check (``depth_check`` of report.json): each trajectory's scale on a line around 1, the band
    where it agrees with the depth shaded."""
    fig = _figure(1.9)
    ax = fig.add_subplot(1, 1, 1)
    rows = [
        (name, check[key])
        for name, key in (("estimate", "estimate_scale"), ("ground truth", "ground_truth_scale"))
        if check.get(key) is not None
    ]
    values = [v for _, v in rows] + [1.0]
    half = max(0.1, max(abs(v - 1.0) for v in values) * 1.3)
    ax.axvspan(1.0 - SCALE_CAUTION, 1.0 + SCALE_CAUTION, color="tab:green", alpha=0.15, label="agrees with depth")
    ax.axvline(1.0, color="tab:green", linewidth=1.0)
    for k, (_, value) in enumerate(rows):
        ax.plot([value], [k], "o", color="tab:blue" if k == 0 else "0.4", markersize=8)
        ax.annotate(f"{value:.3f}", (value, k), textcoords="offset points", xytext=(8, -4), fontsize="small")
    ax.set_yticks(range(len(rows)), [name for name, _ in rows])
    ax.set_ylim(-0.7, len(rows) - 0.3)
    ax.set_xlim(1.0 - half, 1.0 + half)
    ax.set_xlabel("scale of the translations the depth agrees with best (1: the trajectory's own)")
    ax.legend(loc="upper right", fontsize="x-small")
    return _png(fig)


def stage_timings(timings: Mapping[str, float]) -> bytes:
    """Seconds per stage (``timings`` of report.json) as horizontal bars, in stage order from the top."""
    names = list(timings)
    seconds = np.array([float(timings[n]) for n in names])
    fig = _figure(0.6 + 0.32 * max(len(names), 1))
    ax = fig.add_subplot(1, 1, 1)
    y = np.arange(len(names))[::-1]
    ax.barh(y, seconds, color="tab:blue", height=0.6)
    for k, s in zip(y, seconds, strict=True):
        ax.annotate(f"{s:.1f} s", (s, k), textcoords="offset points", xytext=(4, -3), fontsize="small")
    ax.set_yticks(y, names)
    ax.set_xlim(0.0, max(float(seconds.max()) if len(seconds) else 1.0, 1e-3) * 1.15)
    ax.set_xlabel("seconds")
    ax.grid(True, axis="x", linewidth=0.4, alpha=0.5)
    return _png(fig)
