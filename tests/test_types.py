"""The shared vocabulary (recon.types): the canonical order of a mesh."""

from __future__ import annotations

import numpy as np

from recon.types import Mesh


def test_canonical_mesh_order_is_independent_of_the_input_order() -> None:
    rng = np.random.default_rng(0)
    vertices, colors = rng.normal(size=(50, 3)), rng.uniform(size=(50, 3))
    triangles = rng.integers(0, 50, size=(80, 3))
    perm, tperm = rng.permutation(50), rng.permutation(80)
    inverse = np.argsort(perm)
    shuffled = Mesh(vertices[perm], inverse[triangles][tperm], colors[perm])
    a, b = Mesh(vertices, triangles, colors).canonical(), shuffled.canonical()
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.triangles, b.triangles)
    np.testing.assert_array_equal(a.colors, b.colors)
    np.testing.assert_array_equal(a.vertices[a.triangles].sum(), vertices[triangles].sum())
