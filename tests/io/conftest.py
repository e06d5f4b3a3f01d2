"""Tiny on-disk fixtures for the sequence readers, written into tmp_path by each test."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.geometry import make_pose, so3_exp
from recon.io.readers.tum import write_sequence
from recon.types import Intrinsics

W, H = 32, 24
"""Fixture image size (width, height)."""

TINY = Intrinsics(30.0, 31.0, 15.5, 11.5, W, H)


@pytest.fixture
def tiny() -> Intrinsics:
    """The intrinsics of every fixture folder ((W, H) = (32, 24))."""
    return TINY


def colors(n: int, w: int = W, h: int = H, seed: int = 0) -> list[np.ndarray]:
    """n random (h, w, 3) uint8 RGB images."""
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def depths_m(n: int, w: int = W, h: int = H, seed: int = 1) -> list[np.ndarray]:
    """n (h, w) float32 depth maps in metres, 0.5-4 m, a few invalid (0) pixels."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
        d[0, :3] = 0.0
        out.append(d)
    return out


def poses(n: int, seed: int = 2) -> np.ndarray:
    """(n, 4, 4) random camera-to-world poses."""
    rng = np.random.default_rng(seed)
    return np.stack([make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(n)])


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an RGB (H, W, 3) uint8 or single-channel image as PNG/JPEG (by suffix)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    assert cv2.imwrite(str(path), data)


def write_matrix(path: Path, M: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, M)


@pytest.fixture
def make_tum(tmp_path: Path) -> Callable[..., Path]:
    """Factory: a TUM folder of n frames written by write_sequence (``fps`` Hz, ground truth unless poses=False)."""

    def make(name: str = "tum", n: int = 4, with_poses: bool = True, fps: float = 30.0) -> Path:
        folder = tmp_path / name
        times = 1000.0 + np.arange(n) / fps
        write_sequence(folder, colors(n), depths_m(n), times, TINY, poses(n) if with_poses else None)
        return folder

    return make


@pytest.fixture
def make_frames(tmp_path: Path) -> Callable[..., Path]:
    """Factory: a 7-Scenes style folder; frames start at ``first``; intrinsics in the parent if asked."""

    def make(n: int = 3, first: int = 10, intrinsics_in_parent: bool = False, with_poses: bool = True) -> Path:
        folder = tmp_path / "scene" / "seq-01"
        folder.mkdir(parents=True)
        K = TINY.K
        write_matrix((folder.parent if intrinsics_in_parent else folder) / "camera-intrinsics.txt", K)
        for k, (c, d, T) in enumerate(zip(colors(n), depths_m(n), poses(n), strict=True)):
            stem = folder / f"frame-{first + k:06d}"
            write_png(Path(f"{stem}.color.png"), c)
            raw = np.round(d * 1000).astype(np.uint16)
            raw[-1, -1] = 65535
            write_png(Path(f"{stem}.depth.png"), raw)
            if with_poses:
                write_matrix(Path(f"{stem}.pose.txt"), T)
        return folder

    return make


@pytest.fixture
def make_scannet(tmp_path: Path) -> Callable[..., Path]:
    """Factory: an exported ScanNet scene: colour 2x the depth size, frame 1's pose is -inf (lost)."""

    def make(n: int = 3) -> Path:
        folder = tmp_path / "scene0000_00"
        K = np.eye(4)
        K[:3, :3] = TINY.K
        write_matrix(folder / "intrinsic" / "intrinsic_depth.txt", K)
        write_matrix(folder / "intrinsic" / "intrinsic_color.txt", np.diag([60.0, 62.0, 1.0, 1.0]))
        T = poses(n)
        for k, (c, d) in enumerate(zip(colors(n, 2 * W, 2 * H), depths_m(n), strict=True)):
            write_png(folder / "color" / f"{k}.jpg", c)
            write_png(folder / "depth" / f"{k}.png", np.round(d * 1000).astype(np.uint16))
            pose = np.full((4, 4), -np.inf) if k == 1 else T[k]
            write_matrix(folder / "pose" / f"{k}.txt", pose)
        return folder

    return make


@pytest.fixture
def make_open3d(tmp_path: Path) -> Callable[..., Path]:
    """Factory: an Open3D folder (color/ + depth/ + camera JSON, optional trajectory .log)."""

    def make(n: int = 3, with_log: bool = True, with_json: bool = True) -> Path:
        folder = tmp_path / "open3d"
        for k, (c, d) in enumerate(zip(colors(n), depths_m(n), strict=True)):
            write_png(folder / "color" / f"{k:05d}.png", c)
            write_png(folder / "depth" / f"{k:05d}.png", np.round(d * 1000).astype(np.uint16))
        if with_json:
            matrix = TINY.K.T.reshape(-1).tolist()  # column-major
            (folder / "camera.json").write_text(json.dumps({"width": W, "height": H, "intrinsic_matrix": matrix}))
        if with_log:
            write_log(folder / "trajectory.log", poses(n))
        return folder

    return make


def write_log(path: Path, stack: np.ndarray) -> None:
    """An Open3D/Redwood .log trajectory of (N, 4, 4) camera-to-world poses."""
    lines = []
    for k, T in enumerate(stack):
        lines.append(f"{k} {k} {k + 1}")
        lines += [" ".join(f"{v:.12f}" for v in row) for row in T]
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def make_generic(tmp_path: Path) -> Callable[..., Path]:
    """Factory: rgb/imgK.png + depth/imgK.png (mm) and a recon.yaml with the text the test gives."""

    def make(yaml_text: str, n: int = 3) -> Path:
        folder = tmp_path / "generic"
        for k, (c, d) in enumerate(zip(colors(n), depths_m(n), strict=True)):
            write_png(folder / "rgb" / f"img{k}.png", c)
            write_png(folder / "depth" / f"img{k}.png", np.round(d * 1000).astype(np.uint16))
        (folder / "recon.yaml").write_text(yaml_text)
        return folder

    return make
