"""report.html in a real browser: headless Chromium loads a demo run's page, which renders without a script
error and with every image decoded. Chromium is a test requirement (scripts/bootstrap.sh installs it): without
it these tests fail rather than skip, so a broken page cannot pass unseen."""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.demo import demo_config, run_demo
from recon.stages.export.html import Picture, write_report_html

BROWSERS = ("chromium", "chromium-browser", "google-chrome")


def browser() -> str:
    for name in BROWSERS:
        if path := shutil.which(name):
            return path
    pytest.fail("no headless Chromium: install it (scripts/bootstrap.sh does: apt-get install chromium)")


def chromium(page: Path, profile: Path, *args: str) -> subprocess.CompletedProcess[str]:
    command = [browser(), "--headless", "--disable-gpu", "--no-sandbox", f"--user-data-dir={profile}"]
    command += ["--hide-scrollbars", "--virtual-time-budget=10000", *args, page.resolve().as_uri()]
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=False)


@dataclass
class PageCheck:
    """What the page's own script recorded on ``<body>`` once it had loaded."""

    loaded: bool
    images: int
    broken: list[str]
    error: str | None


def load_page(page: Path, profile: Path) -> PageCheck:
    done = chromium(page, profile, "--dump-dom")
    assert done.returncode == 0, done.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", done.stdout)
    assert body is not None, done.stdout[:2000]
    attributes = dict(re.findall(r'data-([a-z]+)="([^"]*)"', body.group(1)))
    broken = attributes.get("broken", "")
    return PageCheck(
        attributes.get("loaded") == "yes",
        int(attributes.get("images", -1)),
        broken.split("|") if broken else [],
        attributes.get("error"),
    )


@pytest.fixture(scope="module")
def demo_page(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """report.html of a small demo run (no training, so it takes seconds)."""
    out = tmp_path_factory.mktemp("demo")
    run_demo(out, n_frames=24, size=(160, 120), config=demo_config(["train.steps=0"]))
    return out / "run" / "report.html"


def test_the_demo_report_renders_in_chromium_with_every_image(demo_page: Path, tmp_path: Path) -> None:
    text = demo_page.read_text()
    expected = text.count("<img ")
    assert expected >= 10  # four mesh views, the trajectory and five plots
    check = load_page(demo_page, tmp_path / "profile")
    assert check.loaded and check.error is None, check
    assert check.images == expected and check.broken == [], check

    shot = tmp_path / "report.png"
    done = chromium(demo_page, tmp_path / "profile", "--window-size=1280,1600", f"--screenshot={shot}")
    assert done.returncode == 0 and shot.is_file(), done.stderr[-2000:]
    image = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    assert image is not None and image.shape[:2] == (1600, 1280)
    verdict_green = np.all(np.abs(image.astype(int) - (238, 248, 238)) < 4, axis=2)  # .verdict.good, BGR
    assert verdict_green[:400].mean() > 0.02  # the verdict box near the top
    assert (image[800:].min(axis=2) < 200).mean() > 0.1  # the mesh views below the key figures are drawn


def test_a_broken_image_is_caught(tmp_path: Path) -> None:
    """The check itself: a page whose image does not decode reports it by its caption."""
    png = cv2.imencode(".png", np.full((20, 30, 3), 128, np.uint8))[1].tobytes()
    pictures = [Picture("fine", png), Picture("not an image", b"\x89PNG broken")]
    page = write_report_html(tmp_path / "report.html", {"title": "t"}, plots=pictures)
    check = load_page(page, tmp_path / "profile")
    assert check.loaded and check.images == 2 and check.broken == ["not an image"], check
