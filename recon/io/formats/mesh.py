"""Triangle mesh files: PLY through Open3D, OBJ and GLB through trimesh, with per-vertex colours.

The interface is plain arrays: vertices (V, 3) float64 metres (in the frame the caller chose, usually
world), triangles (F, 3) int64 vertex indices, colours (V, 3) RGB (float in [0, 1] or uint8 when
writing, float64 in [0, 1] when reading) or None.

Precision on disk: PLY stores float64 positions when given float64 and 8-bit colours; OBJ stores
positions with 8 decimals and colours as decimal fractions; GLB stores float32 positions and 8-bit
colours. Reading OBJ and GLB through trimesh drops vertices that no triangle uses.

Writes are atomic: the file is written under a temporary name with the same suffix in the same folder
(the libraries pick the format from the suffix), then renamed with ``os.replace``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.io.formats.atomic import atomic_path
from recon.types import Mesh

__all__ = ["MESH_SUFFIXES", "mesh_from_open3d", "read_mesh", "write_mesh"]

logger = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj", ".glb")


def write_mesh(
    path: str | os.PathLike,
    vertices: np.ndarray,
    triangles: np.ndarray,
    colors: np.ndarray | None = None,
) -> None:
    """Write a triangle mesh atomically; the format comes from the suffix (.ply, .obj, .glb).

    vertices: (V, 3) float. triangles: (F, 3) integer indices in [0, V). colors: (V, 3) RGB, float in
    [0, 1] or uint8, or None. Raises InputError for an unknown suffix and ValueError for bad arrays or
    an empty mesh (no vertices or no triangles: a fusion that integrated nothing should not pass
    unnoticed).
    """
    path = Path(path)
    suffix = _suffix(path)
    mesh = _checked_arrays(vertices, triangles, colors)
    with atomic_path(path) as temp:
        if suffix == ".ply":
            _write_ply(temp, mesh)
        else:
            _write_trimesh(temp, mesh, suffix[1:])
    logger.debug("wrote %s: %d vertices, %d triangles", path, len(mesh.vertices), len(mesh.triangles))


def read_mesh(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh (.ply through Open3D, .obj / .glb through trimesh).

    Returns vertices (V, 3) float64, triangles (F, 3) int64, colours (V, 3) float64 in [0, 1] or None.
    Raises InputError naming the file when it is missing, unreadable or has no vertices.
    """
    path = Path(path)
    suffix = _suffix(path)
    if not path.is_file():
        raise InputError(path, "file does not exist" if not path.exists() else "is not a file")
    mesh = _read_ply(path) if suffix == ".ply" else _read_trimesh(path)
    if len(mesh.vertices) == 0:
        raise InputError(path, "mesh has no vertices (empty, corrupt or not a mesh file)")
    return mesh


def mesh_from_open3d(mesh: Any) -> Mesh:
    """Arrays of an Open3D mesh: legacy ``geometry.TriangleMesh`` or tensor ``t.geometry.TriangleMesh``.

    Colours are returned as float64 in [0, 1] (None when the mesh has none).
    """
    if hasattr(mesh, "vertex"):  # tensor API
        vertices = mesh.vertex.positions.numpy()
        triangles = mesh.triangle.indices.numpy() if "indices" in mesh.triangle else np.zeros((0, 3))
        colors = mesh.vertex.colors.numpy() if "colors" in mesh.vertex else None
    else:
        vertices = np.asarray(mesh.vertices)
        triangles = np.asarray(mesh.triangles)
        colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    return Mesh(
        np.asarray(vertices, dtype=np.float64).reshape(-1, 3),
        np.asarray(triangles, dtype=np.int64).reshape(-1, 3),
        None if colors is None else _float_colors(colors),
    )


# ------------------------------------------------------------------------------------------- internals


def _suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(
            path, f"unknown mesh format {suffix or '(no suffix)'!r} (supported: {', '.join(MESH_SUFFIXES)})"
        )
    return suffix


def _checked_arrays(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None) -> Mesh:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must be a non-empty (V, 3) array, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain inf or nan")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"triangles must be a non-empty (F, 3) array, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"triangles must hold integer indices, got {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"triangle indices must lie in [0, {len(v)}), found [{f.min()}, {f.max()}]")
    c = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != v.shape:
            raise ValueError(f"colors must be (V, 3) = {v.shape}, got shape {c.shape}")
        c = _float_colors(c)
    return Mesh(v, f.astype(np.int64), c)


def _float_colors(colors: np.ndarray) -> np.ndarray:
    """(V, 3) float64 in [0, 1] from uint8 or float colours; ValueError for floats outside [0, 1]."""
    c = np.asarray(colors)
    if c.dtype == np.uint8:
        return c.astype(np.float64) / 255.0
    c = c.astype(np.float64)
    if not np.isfinite(c).all() or c.min(initial=0.0) < 0.0 or c.max(initial=0.0) > 1.0:
        raise ValueError("float colors must lie in [0, 1] (pass uint8 for 0-255 values)")
    return c


def _uint8_colors(colors: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(colors * 255.0), 0, 255).astype(np.uint8)


def _write_ply(path: Path, mesh: Mesh) -> None:
    import open3d as o3d

    o3d_mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32))
    )
    if mesh.colors is not None:
        o3d_mesh.vertex_colors = o3d.utility.Vector3dVector(mesh.colors)
    ok = o3d.io.write_triangle_mesh(
        str(path),
        o3d_mesh,
        write_ascii=False,
        compressed=False,
        write_vertex_normals=False,
        write_vertex_colors=mesh.colors is not None,
        write_triangle_uvs=False,
        print_progress=False,
    )
    if not ok:
        raise OSError(f"{path}: Open3D could not write the mesh")


def _read_ply(path: Path) -> Mesh:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False, print_progress=False)
    return mesh_from_open3d(mesh)


def _write_trimesh(path: Path, mesh: Mesh, file_type: str) -> None:
    import trimesh

    colors = None
    if mesh.colors is not None:
        rgb = _uint8_colors(mesh.colors)
        colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, dtype=np.uint8)], axis=1)
    tm = trimesh.Trimesh(mesh.vertices, mesh.triangles, vertex_colors=colors, process=False)
    options = {"include_normals": False, "include_texture": False} if file_type == "obj" else {}
    tm.export(str(path), file_type=file_type, **options)


def _read_trimesh(path: Path) -> Mesh:
    import trimesh

    try:
        tm = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for a corrupt file
        raise InputError(path, f"cannot read mesh ({type(exc).__name__}: {exc})") from None
    vertices = np.asarray(tm.vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(tm.faces, dtype=np.int64).reshape(-1, 3)
    colors = None
    visual = getattr(tm, "visual", None)
    if visual is not None and visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors)[:, :3].astype(np.float64) / 255.0
    return Mesh(vertices, triangles, colors)
