"""The report's mesh views: CPU ray casting, back faces skipped, framed, fast on large meshes."""

from __future__ import annotations

import time

import cv2
import numpy as np

from recon.geometry import make_pose, so3_exp
from recon.stages.export.views import VIEWS, MeshScene, MeshView, ViewFrame, encode_png, render_view, render_views
from recon.types import Mesh

# y is down (OpenCV cameras held level), so "up" is -y and a floor faces -y.
FRAME = ViewFrame.from_poses(None)


def quad(corners: np.ndarray, color: tuple[float, float, float]) -> Mesh:
    """Two triangles over four corners (counter-clockwise seen from the side the quad faces)."""
    triangles = np.array([[0, 1, 2], [0, 2, 3]])
    return Mesh(np.asarray(corners, dtype=np.float64), triangles, np.tile(color, (4, 1)).astype(np.float64))


def merge(*meshes: Mesh) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)]),
        np.concatenate([m.colors for m in meshes]),
    )


def floor(color: tuple[float, float, float] = (0.9, 0.1, 0.1), y: float = 1.0) -> Mesh:
    """A 2 m x 2 m floor at height ``y`` (down), facing up (-y)."""
    return quad([[-1, y, -1], [1, y, -1], [1, y, 1], [-1, y, 1]], color)


def test_view_frame_takes_up_from_the_cameras() -> None:
    """Cameras rolled 90 degrees about their optical axis: their image-down axis is world -x, so up is +x."""
    R = so3_exp(np.array([0.0, 0.0, np.pi / 2]))
    poses = np.stack([make_pose(R, [0.1 * k, 0, 0]) for k in range(5)] + [np.full((4, 4), np.nan)])
    frame = ViewFrame.from_poses(poses)
    np.testing.assert_allclose(frame.up, [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(frame.north, [0.0, 0.0, 1.0], atol=1e-9)  # where the first camera looks
    for a, b in ((frame.up, frame.east), (frame.up, frame.north), (frame.east, frame.north)):
        assert abs(a @ b) < 1e-9
    np.testing.assert_allclose(frame.horizontal(np.array([[0.0, 2.0, 3.0]])), [[2.0, 3.0]], atol=1e-9)
    default = ViewFrame.from_poses(None)
    np.testing.assert_allclose(default.up, [0.0, -1.0, 0.0])


def test_floor_from_above_fills_the_picture_in_its_colour() -> None:
    images = render_views(floor(), FRAME, size=(160, 120))
    assert set(images) == {v.name for v in VIEWS}
    top = images["top"].astype(int)
    assert top.shape == (120, 160, 3) and images["top"].dtype == np.uint8
    red = (top[..., 0] > 150) & (top[..., 1] < 60) & (top[..., 2] < 60)
    assert red.mean() > 0.5  # framed to fill the picture: a square floor in a 4:3 picture
    grey = images["normals"].astype(int)
    assert np.ptp(grey[grey.sum(axis=2) < 700], axis=1).max() < 12  # the geometry view has no colour


def test_back_faces_are_seen_through() -> None:
    """A ceiling (facing down, away from a viewer above) hides nothing: from above, the floor under it shows."""
    ceiling = quad([[-1, -1, -1], [-1, -1, 1], [1, -1, 1], [1, -1, -1]], (0.1, 0.1, 0.9))  # faces +y (down)
    scene = MeshScene(merge(floor(), ceiling))
    top = render_view(scene, VIEWS[0], FRAME, (80, 60)).astype(int)
    red = (top[..., 0] > 150) & (top[..., 2] < 60)
    blue = (top[..., 2] > 150) & (top[..., 0] < 60)
    assert red.mean() > 0.5 and blue.mean() == 0.0
    below = MeshView("below", "from below", -90.0)  # from under the floor: the ceiling's front is seen
    bottom = render_view(scene, below, FRAME, (80, 60)).astype(int)
    assert ((bottom[..., 2] > 150) & (bottom[..., 0] < 60)).mean() > 0.5


def test_views_come_in_the_pages_order_each_from_its_own_direction() -> None:
    """A floor and a wall: every view in VIEWS order, and the grey view shows what the oblique from its
    direction shows (the same pixels covered), not the other oblique's picture."""
    wall = quad([[-1, 1, 1], [1, 1, 1], [1, -1, 1], [-1, -1, 1]], (0.1, 0.8, 0.1))  # at z = 1, facing -z
    images = render_views(merge(floor(), wall), FRAME, size=(80, 60))
    assert list(images) == [v.name for v in VIEWS]
    covered = {name: image.sum(axis=2) < 750 for name, image in images.items()}
    assert (covered["normals"] == covered["oblique-a"]).all()
    assert (covered["oblique-a"] != covered["oblique-b"]).mean() > 0.05


def test_empty_mesh_gives_no_views_and_png_round_trips() -> None:
    assert render_views(Mesh.empty(), FRAME) == {}
    image = np.zeros((10, 20, 3), dtype=np.uint8)
    image[..., 0] = 200  # red
    decoded = cv2.imdecode(np.frombuffer(encode_png(image), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(decoded[..., ::-1], image)


def test_a_million_triangle_mesh_renders_in_seconds() -> None:
    """A bumpy 1000 x 500-cell terrain (1 M triangles): every view in well under a minute even on a busy CI
    machine (about 3 s measured on 2 shared cores; the 2.2 M-triangle RedKitchen mesh about 5 s)."""
    n, m = 1001, 501
    x, z = np.meshgrid(np.linspace(-2, 2, n), np.linspace(-1, 1, m))
    y = 1.0 + 0.05 * np.sin(8 * x) * np.cos(6 * z)
    vertices = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    idx = np.arange(n * m).reshape(m, n)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    colors = np.clip(np.stack([0.5 + x, 0.5 + 0 * x, 0.5 - x], axis=-1).reshape(-1, 3), 0, 1)
    mesh = Mesh(vertices, triangles, colors)
    assert len(mesh.triangles) == 1_000_000
    start = time.perf_counter()
    images = render_views(mesh, FRAME)
    seconds = time.perf_counter() - start
    assert seconds < 60.0, seconds
    for image in images.values():
        assert image.shape == (480, 640, 3) and (image.min(axis=2) < 200).mean() > 0.3
