"""The report's pictures: the trajectory plot PNG and the self-contained HTML page."""

from __future__ import annotations

import base64
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.geometry import make_pose
from recon.stages.export.html import Picture, write_report_html, write_trajectory_plot
from recon.types import Trajectory


def circle(n: int = 60, radius: float = 1.0, noise: float = 0.0, seed: int = 0) -> Trajectory:
    """Poses on a circle in the world x-y plane (z = 1.5), camera-to-world, with optional position noise."""
    rng = np.random.default_rng(seed)
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    positions = np.stack([radius * np.cos(phi), radius * np.sin(phi), np.full(n, 1.5)], axis=1)
    positions += rng.normal(scale=noise, size=positions.shape)
    return Trajectory(np.arange(n) / 30.0, np.stack([make_pose(np.eye(3), p) for p in positions]))


def read_png(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None, f"{path} does not decode"
    return image


def test_trajectory_plot_with_ground_truth_and_errors(tmp_path: Path) -> None:
    gt, est = circle(), circle(noise=0.05)
    errors = np.linalg.norm(gt.positions - est.positions, axis=1)
    path = write_trajectory_plot(tmp_path / "trajectory.png", est, gt, errors, loops=[(0, 59)], title="<b>run</b>")
    image = read_png(path)
    assert image.shape[0] > 200 and image.shape[1] > 200
    assert image.std() > 10  # not blank
    colourful = np.ptp(image.astype(int), axis=2) > 60  # the viridis points and colorbar, not grey lines
    assert colourful.mean() > 0.005
    assert sorted(os.listdir(tmp_path)) == ["trajectory.png"]  # atomic: no temporary left behind


def test_trajectory_plot_estimate_only_and_indexed_errors(tmp_path: Path) -> None:
    est = circle(n=30)
    image = read_png(write_trajectory_plot(tmp_path / "est.png", est))
    assert image.std() > 10
    # Errors for a subset of the poses (as AteResult.errors with AteResult.est_index).
    path = write_trajectory_plot(tmp_path / "sub.png", est, circle(n=30), np.full(10, 0.1), error_index=np.arange(10))
    assert read_png(path).std() > 10
    with pytest.raises(ValueError, match="error_index"):
        write_trajectory_plot(tmp_path / "bad.png", est, None, np.zeros(5))
    assert not (tmp_path / "bad.png").exists()


def test_trajectory_plot_picks_the_axes_of_largest_spread(tmp_path: Path) -> None:
    """A vertical circle (x-z plane) still plots as a circle, not as a line."""
    flat = circle()
    poses = flat.poses.copy()
    poses[:, :3, 3] = flat.positions[:, [0, 2, 1]]
    image = read_png(write_trajectory_plot(tmp_path / "xz.png", Trajectory(flat.timestamps, poses)))
    blue = (image[..., 0] > 150) & (image[..., 2] < 120)  # tab:blue in BGR
    rows, cols = np.nonzero(blue)
    assert np.ptp(rows) > 100 and np.ptp(cols) > 100


def test_report_html_has_numbers_images_and_escapes(tmp_path: Path) -> None:
    png = write_trajectory_plot(tmp_path / "trajectory.png", circle(), circle(noise=0.02))
    report = {
        "title": "seq <script>alert(1)</script>",
        "summary": {"sequence": "<script>alert('x')</script>", "frames": 1234, "keyframes": 321, "edges": 987},
        "timings": {"register": 12.5, "loops": 3.25, "optimize": np.float64(0.75)},
        "metrics": {"ate": {"rmse": 0.0123, "max": 0.0456}, "rpe": {"translation_rmse": 0.00789}},
        "loops": [
            {"i": 3, "j": 140, "accepted": True, "reason": "", "overlap": 0.912},
            {"i": 7, "j": 77, "accepted": False, "reason": "overlap 0.05 < 0.3 & <b>", "overlap": 0.05},
        ],
        "failures": ["pair 5-6 failed (RANSAC found no pose)"],
        "notes": {"<img src=x onerror=alert(1)>": "value"},
    }
    path = write_report_html(
        tmp_path / "report.html", report, {"trajectory <top>": png, "missing": tmp_path / "no.png"}
    )
    text = path.read_text(encoding="utf-8")
    for number in ("1234", "321", "987", "12.5", "3.25", "0.75", "0.0123", "0.0456", "0.00789", "0.912", "140"):
        assert number in text, number
    assert "1 kept, 1 rejected of 2 candidates" in text
    assert "pair 5-6 failed" in text
    assert text.count("<script") == 1 and "<img src=x" not in text and "<b>" not in text  # only the page's own
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;" in text
    assert "trajectory &lt;top&gt;" in text and "image not available" in text
    # The image is embedded and decodes back to the PNG; nothing is fetched from elsewhere.
    match = re.search(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert match is not None
    assert base64.b64decode(match.group(1)) == png.read_bytes()
    assert not re.search(r'(src|href)="(?!data:|report\.json")', text)  # only the link to report.json beside it
    assert '<a href="report.json">' in text
    assert sorted(os.listdir(tmp_path)) == ["report.html", "trajectory.png"]


def test_report_page_puts_the_verdict_and_key_figures_first_and_embeds_pictures(tmp_path: Path) -> None:
    report = {
        "title": "recon run: room",
        "summary": {
            "sequence": "room",
            "frames": 100,
            "frames_reconstructed": 100,
            "keyframes": 20,
            "segments": 1,
            "edges_odometry": 19,
            "edges_skip": 18,
            "edges_bridge": 0,
            "edges_refined": 37,
            "mesh_vertices": 5000,
            "mesh_triangles": 9000,
            "method": "learned+refine",
        },
        "metrics": {"ate": {"rmse_m": 0.0123, "max_m": 0.03, "matched": 100}},
        "depth_check": {"gap_frames": 5, "estimate_scale": 1.01},
        "edges": {"odometry": {"count": 19, "failed": 0}},
        "loops": [],
        "failures": [],
    }
    view = Picture("From above", b"\x89PNG-view", "a note <on> reading it")
    plot = Picture("Time per stage", b"\x89PNG-plot")
    text = write_report_html(tmp_path / "report.html", report, views=[view], plots=[plot]).read_text()
    order = [text.index(s) for s in ('class="verdict good"', "Key figures", "The mesh", "Plots", "All numbers")]
    assert order == sorted(order)
    assert "Trustworthy." in text and "1.23 cm" in text  # the ATE in words, with a unit
    assert "Frames in the reconstruction" in text and "100 of 100 (100%)" in text
    key_figures = text[text.index("Key figures") : text.index("The mesh")]
    assert "edges_skip" not in key_figures and "frames_reconstructed" not in key_figures  # plain names only
    for picture in (view, plot):
        assert base64.b64encode(picture.data).decode() in text
    assert "a note &lt;on&gt; reading it" in text
    assert "<script>" in text and "data-loaded" in text  # the browser test's marker
