"""The run report's pictures: a trajectory plot (PNG) and a one-page HTML report, both written atomically.

- ``write_trajectory_plot``: a top view of the estimated trajectory (the two world axes of largest spread),
  coloured by per-pose ATE error when the ground truth is given, the ground truth as a grey line.
- ``write_report_html``: one self-contained HTML page (inline CSS, images embedded as base64 data URIs, no
  scripts, nothing fetched) rendering a report ``dict``; every text from the report is HTML-escaped.

The report dict is free-form; these keys, when present, get their own section, in this order:
``title`` (str), ``summary`` (flat dict: sequence, frames, keyframes, edges, ...), ``timings`` (stage ->
seconds), ``metrics`` (e.g. ``{"ate": {...}, "rpe": {...}}``), ``depth_check`` (flat dict, e.g.
``recon.stages.export.files.depth_check``), ``loops`` (list of dicts, one per verified
candidate, with ``accepted``: the kept/rejected table, e.g. ``recon.stages.loops.LoopEdge.summary()``) and
``failures`` (list of str or dicts). Every other key is rendered generically after them.
"""

from __future__ import annotations

import base64
import html
import logging
import math
import os
from collections.abc import Mapping
from collections.abc import Sequence as SequenceABC
from pathlib import Path
from typing import Any

import numpy as np

from recon.geometry import transform_points
from recon.io.formats.atomic import atomic_path, atomic_write_text
from recon.types import Trajectory

__all__ = ["render_report_html", "write_report_html", "write_trajectory_plot"]

logger = logging.getLogger(__name__)

_AXIS_NAMES = ("x", "y", "z")
_IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".svg": "image/svg+xml"}

# ------------------------------------------------------------------------------------------ trajectory plot


def write_trajectory_plot(
    path: str | os.PathLike,
    estimate: Trajectory,
    ground_truth: Trajectory | None = None,
    errors: np.ndarray | None = None,
    *,
    error_index: np.ndarray | None = None,
    alignment: np.ndarray | None = None,
    loops: SequenceABC[tuple[int, int]] = (),
    title: str = "",
    dpi: int = 120,
) -> Path:
    """Top view of a trajectory as a PNG at ``path`` (written atomically). Returns the path.

    estimate: ``T_world_cam`` poses (camera-to-world, metres). alignment: optional (4, 4) similarity
    applied to the estimate's positions first (e.g. ``recon.evaluate.AteResult.alignment``, which maps the
    estimate onto the ground truth). ground_truth: drawn as a grey line in its own world frame. errors:
    per-pose ATE errors in metres, (N,) aligned with the estimate's poses, or (M,) for the poses
    ``error_index`` (M,) names (``AteResult.errors`` with ``AteResult.est_index``); the estimate is then
    coloured by error with a colorbar. loops: (i, j) index pairs into the estimate, drawn as thin lines.
    The two world axes along which the positions spread most are plotted, with equal aspect.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    est = _positions(estimate, alignment)
    gt = ground_truth.positions if ground_truth is not None and len(ground_truth) else None
    ax0, ax1 = _plot_axes(est if gt is None else np.concatenate([est, gt]))
    fig = Figure(figsize=(6.4, 5.2), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if gt is not None:
        ax.plot(gt[:, ax0], gt[:, ax1], color="0.6", linewidth=2.0, label="ground truth", zorder=1)
    _draw_loops(ax, est, loops, ax0, ax1)
    _draw_estimate(fig, ax, est, _per_pose_errors(errors, error_index, len(est)), ax0, ax1)
    ax.set_xlabel(f"{_AXIS_NAMES[ax0]} [m]")
    ax.set_ylabel(f"{_AXIS_NAMES[ax1]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.4, alpha=0.5)
    ax.legend(loc="best", fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    with atomic_path(path) as temp:
        fig.savefig(temp, format="png")
    return Path(path)


def _positions(trajectory: Trajectory, alignment: np.ndarray | None) -> np.ndarray:
    """(N, 3) camera centres, moved by the (4, 4) ``alignment`` when given."""
    positions = trajectory.positions
    return positions if alignment is None else transform_points(np.asarray(alignment, dtype=np.float64), positions)


def _plot_axes(points: np.ndarray) -> tuple[int, int]:
    """The two coordinate axes (in increasing order) along which ``points`` (N, 3) spread most."""
    if len(points) == 0:
        return 0, 1
    spread = np.ptp(points, axis=0)
    a, b = sorted(np.argsort(-spread, kind="stable")[:2])
    return int(a), int(b)


def _per_pose_errors(errors: np.ndarray | None, index: np.ndarray | None, n: int) -> np.ndarray | None:
    """(n,) errors per estimate pose (NaN where none), or None when no errors are given."""
    if errors is None:
        return None
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if index is None:
        if len(errors) != n:
            raise ValueError(f"{len(errors)} errors for {n} poses: pass error_index")
        return errors
    index = np.asarray(index, dtype=np.int64).reshape(-1)
    if len(index) != len(errors):
        raise ValueError(f"{len(errors)} errors for {len(index)} indices")
    out = np.full(n, np.nan)
    out[index] = errors
    return out


def _draw_estimate(fig: Any, ax: Any, est: np.ndarray, errors: np.ndarray | None, ax0: int, ax1: int) -> None:
    """The estimate as a line, coloured by error (with a colorbar) where errors are given."""
    if len(est) == 0:
        return
    x, y = est[:, ax0], est[:, ax1]
    if errors is None or not np.any(np.isfinite(errors)):
        ax.plot(x, y, color="tab:blue", linewidth=1.5, label="estimate", zorder=2)
    else:
        ax.plot(x, y, color="0.2", linewidth=0.6, label="estimate", zorder=2)
        ok = np.isfinite(errors)
        points = ax.scatter(x[ok], y[ok], c=errors[ok], cmap="viridis", s=10, zorder=3, linewidths=0)
        fig.colorbar(points, ax=ax, label="ATE error [m]", shrink=0.85)
    ax.plot(x[:1], y[:1], marker="o", color="tab:green", linestyle="none", label="start", zorder=4)


def _draw_loops(ax: Any, est: np.ndarray, loops: SequenceABC[tuple[int, int]], ax0: int, ax1: int) -> None:
    """Thin lines between the estimate positions of each loop (i, j)."""
    drawn = False
    for i, j in loops:
        if 0 <= i < len(est) and 0 <= j < len(est):
            label = None if drawn else "loop closures"
            ax.plot(est[[i, j], ax0], est[[i, j], ax1], color="tab:red", linewidth=0.6, alpha=0.6, label=label)
            drawn = True


# ----------------------------------------------------------------------------------------------------- HTML

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 72em;
       padding: 0 1em; color: #222; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.kept td { background: #eef8ee; } tr.rejected td { background: #fbeeee; }
figure { display: inline-block; margin: 0.5em 1em 1em 0; } figcaption { font-size: 0.9em; color: #555; }
img { max-width: 100%; border: 1px solid #ddd; } .muted { color: #777; }
"""

_SECTIONS = (
    ("summary", "Summary"),
    ("timings", "Stage timings (s)"),
    ("metrics", "Accuracy against ground truth"),
    ("depth_check", "Depth check: the scale of the translations the depth agrees with (1: metric)"),
    ("loops", "Loop closures"),
    ("failures", "Failures"),
)


def write_report_html(
    path: str | os.PathLike, report: Mapping[str, Any], images: Mapping[str, str | os.PathLike] | None = None
) -> Path:
    """Write ``report`` (see the module docstring) as one self-contained HTML page at ``path``, atomically.

    images: caption -> image file (PNG, JPEG or SVG), embedded as base64 data URIs in the given order; a
    missing file is noted on the page instead. Returns the path.
    """
    atomic_write_text(path, render_report_html(report, images or {}))
    return Path(path)


def render_report_html(report: Mapping[str, Any], images: Mapping[str, str | os.PathLike]) -> str:
    """The HTML text of ``write_report_html``."""
    title = str(report.get("title") or "recon report")
    body = [f"<h1>{_esc(title)}</h1>"]
    for key, heading in _SECTIONS:
        if key in report:
            body.append(f"<h2>{_esc(heading)}</h2>")
            body.append(_render_loops(report[key]) if key == "loops" else _render_value(report[key]))
    if images:
        body.append("<h2>Plots</h2>")
        body.extend(_render_image(caption, Path(file)) for caption, file in images.items())
    for key, value in report.items():
        if key != "title" and key not in dict(_SECTIONS):
            body.append(f"<h2>{_esc(key)}</h2>")
            body.append(_render_value(value))
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        f"<title>{_esc(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )


def _esc(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _fmt(value: Any) -> str:
    """Display text of a scalar: floats with 4 significant digits, non-finite as 'n/a'."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}" if math.isfinite(value) else "n/a"
    if value is None:
        return "n/a"
    return str(value)


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(value, str | int | float | bool | np.generic | os.PathLike)


def _cell(value: Any) -> str:
    """One escaped table cell; numbers right-aligned, nested values rendered in place."""
    if _is_scalar(value):
        numeric = isinstance(value, int | float | np.number) and not isinstance(value, bool)
        return f'<td class="num">{_esc(_fmt(value))}</td>' if numeric else f"<td>{_esc(_fmt(value))}</td>"
    return f"<td>{_render_value(value)}</td>"


def _render_value(value: Any) -> str:
    """Generic HTML of a report value: scalar, mapping (two-column table), list of mappings (table) or list."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if _is_scalar(value):
        return f"<p>{_esc(_fmt(value))}</p>"
    if isinstance(value, Mapping):
        if not value:
            return '<p class="muted">none</p>'
        rows = "".join(f"<tr><th>{_esc(k)}</th>{_cell(v)}</tr>" for k, v in value.items())
        return f"<table>{rows}</table>"
    items = list(value)
    if not items:
        return '<p class="muted">none</p>'
    if all(isinstance(item, Mapping) for item in items):
        return _table(items)
    return "<ul>" + "".join(f"<li>{_esc(_fmt(v)) if _is_scalar(v) else _render_value(v)}</li>" for v in items) + "</ul>"


def _table(rows: list[Mapping[str, Any]], row_class: list[str] | None = None) -> str:
    """A table with one column per key (in first-seen order) and one row per mapping."""
    columns: list[str] = []
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    head = "".join(f"<th>{_esc(c)}</th>" for c in columns)
    lines = []
    for k, row in enumerate(rows):
        cls = f' class="{_esc(row_class[k])}"' if row_class else ""
        lines.append(f"<tr{cls}>" + "".join(_cell(row.get(c)) for c in columns) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(lines)}</table>"


def _render_loops(loops: Any) -> str:
    """The loop table: a kept/rejected count, then one row per candidate, kept rows first."""
    items = [dict(item) for item in (loops or [])]
    if not items:
        return '<p class="muted">no loop-closure candidates</p>'
    kept = [x for x in items if x.get("accepted")]
    rejected = [x for x in items if not x.get("accepted")]
    rows = kept + rejected
    classes = ["kept"] * len(kept) + ["rejected"] * len(rejected)
    return f"<p>{len(kept)} kept, {len(rejected)} rejected of {len(items)} candidates.</p>" + _table(rows, classes)


def _render_image(caption: str, file: Path) -> str:
    """A figure with the image embedded as a data URI (or a note when the file cannot be read)."""
    mime = _IMAGE_TYPES.get(file.suffix.lower(), "application/octet-stream")
    try:
        data = base64.b64encode(file.read_bytes()).decode("ascii")
    except OSError as exc:
        logger.warning("report image %s not embedded: %s", file, exc)
        return f'<p class="muted">{_esc(caption)}: image not available ({_esc(file.name)})</p>'
    return (
        f'<figure><img src="data:{mime};base64,{data}" alt="{_esc(caption)}">'
        f"<figcaption>{_esc(caption)}</figcaption></figure>"
    )
