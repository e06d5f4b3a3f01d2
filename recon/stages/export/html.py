"""The run report's page and trajectory plot, both written atomically.

- ``write_trajectory_plot``: a top view of the estimated trajectory (the two world axes of largest spread),
  coloured by per-pose ATE error when the ground truth is given, the ground truth as a grey line.
- ``write_report_html``: one self-contained HTML page (inline CSS, images embedded as base64 data URIs,
  nothing fetched; a link to report.json beside it) rendering a report ``dict``; every text from the report
  is HTML-escaped. A small inline script marks ``<body>`` once the page has loaded (``data-loaded``,
  ``data-images``: how many images, ``data-broken``: the captions of those that did not decode,
  ``data-error``: a script error), for a headless browser to check.

The page reads, from the top: the verdict and the key figures (``recon.stages.export.verdict``), the mesh
views and the plots (``Picture``s from ``recon.stages.export.figures``), the loop-closure table (``loops``:
one dict per verified candidate, with ``accepted``), the ``failures`` (list of str or dicts), then every
section of the report as tables, folded (``summary``, ``timings``, ``metrics``, ``depth_check`` first, then
the other keys).
"""

from __future__ import annotations

import base64
import html
import logging
import math
import os
from collections.abc import Mapping
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from recon.geometry import transform_points
from recon.io.formats.atomic import atomic_path, atomic_write_text
from recon.stages.export.verdict import key_figures, verdict
from recon.stages.export.views import MESH_NOTE
from recon.types import Trajectory

__all__ = ["Picture", "render_report_html", "write_report_html", "write_trajectory_plot"]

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


@dataclass(frozen=True)
class Picture:
    """An image for the page: ``caption``, the encoded ``data`` (``mime``), and ``note``: how to read it."""

    caption: str
    data: bytes
    note: str = ""
    mime: str = "image/png"


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto; max-width: 84em;
       padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } .sub { color: #666; margin-top: 0; }
h2 { font-size: 1.25em; margin-top: 1.6em; border-bottom: 1px solid #ddd; }
.verdict { padding: 0.8em 1.1em; border-radius: 6px; border-left: 8px solid; margin: 1em 0; }
.verdict.good { background: #eef8ee; border-color: #2e9b45; } .verdict.caution { background: #fff7e6;
  border-color: #e69a00; } .verdict.bad { background: #fbeeee; border-color: #c9302c; }
.verdict strong { font-size: 1.2em; } .verdict ul { margin: 0.4em 0 0; padding-left: 1.3em; }
.verdict li.ok { color: #3a6b45; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.figures th { background: none; font-weight: 600; width: 20em; } table.figures td { min-width: 24em; }
tr.kept td { background: #eef8ee; } tr.rejected td { background: #fbeeee; }
.grid { display: flex; flex-wrap: wrap; gap: 1em; }
figure { margin: 0.5em 0 1em; flex: 1 1 30em; max-width: 52em; }
figcaption { font-size: 0.9em; color: #444; } figcaption .cap { font-weight: 600; color: #222; }
img { max-width: 100%; border: 1px solid #ddd; } .muted { color: #777; }
details { margin: 0.6em 0; } summary { cursor: pointer; font-weight: 600; }
"""

# Marks the page with what a browser found: how many images decoded, which did not, any script error.
_CHECK_SCRIPT = """
window.addEventListener("error", function (e) { document.body.setAttribute("data-error", String(e.message)); });
window.addEventListener("load", function () {
  var images = Array.prototype.slice.call(document.images);
  var broken = images.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  document.body.setAttribute("data-images", String(images.length));
  document.body.setAttribute("data-broken", broken.map(function (i) { return i.alt; }).join("|"));
  document.body.setAttribute("data-loaded", "yes");
});
"""

_DETAILS = (
    ("summary", "Summary (raw counts)"),
    ("timings", "Stage timings (s)"),
    ("metrics", "Accuracy against ground truth"),
    ("depth_check", "Depth check: the scale of the translations the depth agrees with (1: metric)"),
)
_SHOWN = {"title", "loops", "failures", *dict(_DETAILS)}
_LONG_TABLE = 15
"""Loop tables with more rows than this are folded."""


def write_report_html(
    path: str | os.PathLike,
    report: Mapping[str, Any],
    images: Mapping[str, str | os.PathLike] | None = None,
    *,
    views: SequenceABC[Picture] = (),
    plots: SequenceABC[Picture] = (),
    json_name: str = "report.json",
) -> Path:
    """Write ``report`` (see the module docstring) as one self-contained HTML page at ``path``, atomically.

    images: caption -> image file (PNG, JPEG or SVG), shown first among the plots; a missing file is noted on
    the page instead. views: the mesh's pictures; plots: the other plots (``recon.stages.export.figures``).
    Every image is embedded as a base64 data URI. json_name: the report's JSON beside the page (linked).
    Returns the path.
    """
    atomic_write_text(path, render_report_html(report, images or {}, views=views, plots=plots, json_name=json_name))
    return Path(path)


def render_report_html(
    report: Mapping[str, Any],
    images: Mapping[str, str | os.PathLike],
    *,
    views: SequenceABC[Picture] = (),
    plots: SequenceABC[Picture] = (),
    json_name: str = "report.json",
) -> str:
    """The HTML text of ``write_report_html``."""
    title = str(report.get("title") or "recon report")
    body = [f"<h1>{_esc(title)}</h1>", _render_subtitle(report.get("summary", {})), _render_verdict(report)]
    body.append("<h2>Key figures</h2>")
    body.append(_render_figures(key_figures(report)))
    if views:
        body.append("<h2>The mesh</h2>")
        body.append(f'<p class="muted">{_esc(MESH_NOTE)}</p>')
        body.append('<div class="grid">' + "".join(_render_picture(p) for p in views) + "</div>")
    files = [_file_picture(caption, Path(file)) for caption, file in images.items()]
    if files or plots:
        body.append("<h2>Plots</h2>")
        body.append('<div class="grid">' + "".join(files) + "".join(_render_picture(p) for p in plots) + "</div>")
    if "loops" in report:
        body.append("<h2>Loop closures</h2>")
        body.append(_render_loops(report["loops"]))
    if "failures" in report:
        body.append("<h2>Failures</h2>")
        body.append(_render_value(report["failures"]))
    body.append("<h2>All numbers</h2>")
    body.append(
        f'<p>Every number of the run is in <a href="{_esc(json_name)}">{_esc(json_name)}</a>, beside this page; '
        "the sections below show them as tables.</p>"
    )
    sections = [(key, heading) for key, heading in _DETAILS if key in report]
    sections += [(key, key) for key in report if key not in _SHOWN]
    body.extend(
        f"<details><summary>{_esc(heading)}</summary>{_render_value(report[key])}</details>"
        for key, heading in sections
    )
    return (
        '<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>{_esc(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + f"\n<script>{_CHECK_SCRIPT}</script>\n</body>\n</html>\n"
    )


def _render_subtitle(summary: Mapping[str, Any]) -> str:
    parts = [str(summary[k]) for k in ("sequence", "format", "source") if summary.get(k)]
    return f'<p class="sub">{_esc(" · ".join(parts))}</p>' if parts else ""


def _render_verdict(report: Mapping[str, Any]) -> str:
    """The verdict box: the headline, then the problems (worst first) and the checks that passed."""
    v = verdict(report)
    if v.problems:
        lead = "; ".join(v.problems)
        lead = lead[0].upper() + lead[1:] + "."
    else:
        lead = "Every check this run can make passed."
    items = "".join(f'<li class="ok">{_esc(c[0].upper() + c[1:])}.</li>' for c in v.checks)
    return (
        f'<div class="verdict {_esc(v.level)}"><strong>{_esc(v.headline)}.</strong> {_esc(lead)}'
        + (f"<ul>{items}</ul>" if items else "")
        + "</div>"
    )


def _render_figures(rows: list[tuple[str, str]]) -> str:
    return (
        '<table class="figures">'
        + "".join(f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>" for k, v in rows)
        + "</table>"
    )


def _render_picture(picture: Picture) -> str:
    data = base64.b64encode(picture.data).decode("ascii")
    note = f"<br>{_esc(picture.note)}" if picture.note else ""
    return (
        f'<figure><img src="data:{_esc(picture.mime)};base64,{data}" alt="{_esc(picture.caption)}">'
        f'<figcaption><span class="cap">{_esc(picture.caption)}</span>{note}</figcaption></figure>'
    )


def _file_picture(caption: str, file: Path) -> str:
    """A figure of an image file (or a note when the file cannot be read)."""
    mime = _IMAGE_TYPES.get(file.suffix.lower(), "application/octet-stream")
    try:
        data = file.read_bytes()
    except OSError as exc:
        logger.warning("report image %s not embedded: %s", file, exc)
        return f'<p class="muted">{_esc(caption)}: image not available ({_esc(file.name)})</p>'
    return _render_picture(Picture(caption, data, mime=mime))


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
    """The loop table: a kept/rejected count, then one row per candidate, kept rows first (folded when long)."""
    items = [dict(item) for item in (loops or [])]
    if not items:
        return '<p class="muted">no loop-closure candidates</p>'
    kept = [x for x in items if x.get("accepted")]
    rejected = [x for x in items if not x.get("accepted")]
    rows = kept + rejected
    classes = ["kept"] * len(kept) + ["rejected"] * len(rejected)
    table = _table(rows, classes)
    if len(rows) > _LONG_TABLE:
        table = f"<details><summary>All {len(rows)} candidates</summary>{table}</details>"
    return f"<p>{len(kept)} kept, {len(rejected)} rejected of {len(items)} candidates.</p>" + table
