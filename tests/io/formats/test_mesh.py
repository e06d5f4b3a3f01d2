"""Mesh files: PLY / OBJ / GLB round trips with vertex colours, atomic writes, errors."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from recon.errors import InputError
from recon.io.formats.mesh import mesh_from_open3d, read_mesh, write_mesh


def grid_mesh(n: int = 12, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An n x n vertex height field (every vertex used), triangles shuffled, random colours."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    vertices = np.stack([u.ravel() * 0.1, v.ravel() * 0.1, rng.uniform(0.5, 2.0, n * n)], axis=1)
    a = (np.arange(n - 1)[None, :] + n * np.arange(n - 1)[:, None]).ravel()
    triangles = np.concatenate([np.stack([a, a + 1, a + n], 1), np.stack([a + 1, a + n + 1, a + n], 1)])
    triangles = triangles[rng.permutation(len(triangles))]
    colors = rng.uniform(0.0, 1.0, (n * n, 3))
    return vertices, triangles, colors


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_round_trip_with_float_colors(tmp_path: Path, suffix: str) -> None:
    vertices, triangles, colors = grid_mesh()
    path = tmp_path / f"mesh{suffix}"
    write_mesh(path, vertices, triangles, colors)
    v, f, c = read_mesh(path)
    assert v.shape == vertices.shape and f.shape == triangles.shape
    assert v.dtype == np.float64 and f.dtype == np.int64
    assert np.abs(v - vertices).max() < 1e-6  # GLB stores float32
    assert np.array_equal(f, triangles)
    assert c is not None and c.shape == colors.shape
    assert np.abs(c - colors).max() <= 0.5 / 255 + 1e-9
    assert sorted(os.listdir(tmp_path)) == [path.name]


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_uint8_colors_round_trip_exactly(tmp_path: Path, suffix: str) -> None:
    vertices, triangles, _ = grid_mesh(seed=1)
    colors = np.random.default_rng(1).integers(0, 256, (len(vertices), 3)).astype(np.uint8)
    path = tmp_path / f"mesh{suffix}"
    write_mesh(path, vertices, triangles, colors)
    _, _, c = read_mesh(path)
    assert c is not None
    assert np.array_equal(np.rint(c * 255).astype(np.uint8), colors)


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_no_colors(tmp_path: Path, suffix: str) -> None:
    vertices, triangles, _ = grid_mesh(seed=2)
    path = tmp_path / f"mesh{suffix}"
    write_mesh(path, vertices, triangles)
    v, f, c = read_mesh(path)
    assert len(v) == len(vertices) and len(f) == len(triangles)
    assert c is None


def test_ply_keeps_float64_positions(tmp_path: Path) -> None:
    vertices, triangles, colors = grid_mesh(seed=3)
    path = tmp_path / "mesh.ply"
    write_mesh(path, vertices, triangles, colors)
    assert np.array_equal(read_mesh(path).vertices, vertices)


def test_replaces_existing_file(tmp_path: Path) -> None:
    path = tmp_path / "mesh.ply"
    path.write_text("old")
    vertices, triangles, colors = grid_mesh(n=4)
    write_mesh(path, vertices, triangles, colors)
    assert len(read_mesh(path).triangles) == len(triangles)
    assert sorted(os.listdir(tmp_path)) == ["mesh.ply"]


def test_unknown_suffix_and_missing_file(tmp_path: Path) -> None:
    vertices, triangles, _ = grid_mesh(n=3)
    with pytest.raises(InputError, match=r"mesh\.stl: unknown mesh format '.stl'"):
        write_mesh(tmp_path / "mesh.stl", vertices, triangles)
    with pytest.raises(InputError, match="unknown mesh format"):
        read_mesh(tmp_path / "mesh.xyz")
    with pytest.raises(InputError, match="does not exist"):
        read_mesh(tmp_path / "missing.ply")


def test_empty_or_bad_file_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "broken.ply"
    path.write_bytes(b"not a ply file at all")
    with pytest.raises(InputError, match="broken.ply"):
        read_mesh(path)


def test_bad_arrays_are_rejected(tmp_path: Path) -> None:
    vertices, triangles, colors = grid_mesh(n=3)
    path = tmp_path / "mesh.ply"
    with pytest.raises(ValueError, match="empty|non-empty"):
        write_mesh(path, vertices, triangles[:0])
    with pytest.raises(ValueError, match="indices must lie"):
        write_mesh(path, vertices, triangles + len(vertices))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        write_mesh(path, vertices, triangles, colors * 255)
    with pytest.raises(ValueError, match="colors must be"):
        write_mesh(path, vertices, triangles, colors[:-1])
    assert not path.exists()


def test_mesh_from_open3d_legacy_and_tensor() -> None:
    import open3d as o3d

    vertices, triangles, colors = grid_mesh(n=4)
    legacy = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    legacy.vertex_colors = o3d.utility.Vector3dVector(colors)
    v, f, c = mesh_from_open3d(legacy)
    assert np.array_equal(v, vertices) and np.array_equal(f, triangles) and np.array_equal(c, colors)
    tensor = o3d.t.geometry.TriangleMesh.from_legacy(legacy)
    v, f, c = mesh_from_open3d(tensor)
    assert np.allclose(v, vertices) and np.array_equal(f, triangles) and np.allclose(c, colors, atol=1e-6)
