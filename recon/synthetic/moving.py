"""Moving objects of the synthetic room: a person-sized figure (a stack of boxes) or a box, each walking an arc
around the far side of the room, across the looping camera's view.

Each object's geometry is a ``SyntheticScene`` in its own frame (metres, z up, origin on the floor under its
centre, facing +x), textured like the room; its path is one ``T_world_obj`` (4, 4) per frame. The path is an arc of
an ellipse ``_PATH_MARGIN`` metres outside the camera's (between the camera path and the furniture along the walls),
walked against the camera's direction of travel, so the object passes opposite the camera, where the camera looks,
and crosses its view once. Object ``k`` of ``K`` is opposite the camera at frame ``n * (k + 1) / (K + 1)``; its
shape, walking speed and the exact crossing point are drawn from the seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recon.geometry import make_pose
from recon.synthetic.scene import ROOM_SIZE, SyntheticScene, make_box_object

__all__ = ["PATH_MARGIN", "WALKING_SPEED", "MovingObject", "make_moving_objects", "make_object_shape"]

PATH_MARGIN = (0.6, 0.55)
"""Metres the objects' ellipse lies outside the camera path's along world x and y."""

WALKING_SPEED = {"person": (0.7, 1.2), "box": (0.4, 0.8)}
"""Walking speed range in metres per second per kind."""


@dataclass(frozen=True)
class MovingObject:
    """One moving object: ``kind`` (``person`` or ``box``), ``shape`` in the object frame, and ``poses``
    (N, 4, 4) float64 ``T_world_obj`` per frame (object-to-world, metres)."""

    kind: str
    shape: SyntheticScene
    poses: np.ndarray

    def at(self, frame: int) -> SyntheticScene:
        """The object in the world frame at ``frame``."""
        return self.shape.moved(self.poses[frame])


def object_path_radii(path_radii: tuple[float, float]) -> tuple[float, float]:
    """The objects' ellipse radii (metres along world x and y) for a camera path of ``path_radii``."""
    return (path_radii[0] + PATH_MARGIN[0], path_radii[1] + PATH_MARGIN[1])


def path_fits(path_radii: tuple[float, float]) -> bool:
    """Whether the objects' ellipse keeps 0.4 m (an object's half-width plus a margin) inside the walls."""
    rx, ry = object_path_radii(path_radii)
    return rx + 0.4 < ROOM_SIZE[0] / 2 and ry + 0.4 < ROOM_SIZE[1] / 2


def _person(rng: np.random.Generator) -> tuple[list[tuple[np.ndarray, np.ndarray, float]], list[int]]:
    """Legs, torso, arms and head (boxes; centre, size, yaw) of a standing figure 1.6-1.85 m tall, facing +x;
    materials: 0 trousers, 1 shirt (arms too), 2 head."""
    height = float(rng.uniform(1.6, 1.85))
    leg, torso, head = 0.48 * height, 0.34 * height, 0.13 * height
    width = float(rng.uniform(0.36, 0.44))
    parts = [(np.array([0.0, side * width / 4, leg / 2]), np.array([0.16, 0.15, leg]), 0.0) for side in (-1.0, 1.0)]
    parts.append((np.array([0.0, 0.0, leg + torso / 2]), np.array([0.24, width, torso]), 0.0))
    arm = 0.9 * torso
    for side in (-1.0, 1.0):
        parts.append(
            (np.array([0.0, side * (width / 2 + 0.05), leg + torso - arm / 2]), np.array([0.1, 0.09, arm]), 0.0)
        )
    top = leg + torso + 0.03
    parts.append((np.array([0.0, 0.0, top + head / 2]), np.array([0.2, 0.17, head]), 0.0))
    return parts, [0, 0, 1, 1, 1, 2]


def _box_shape(rng: np.random.Generator) -> tuple[list[tuple[np.ndarray, np.ndarray, float]], list[int]]:
    """A crate on wheels: one box 0.5-0.7 x 0.4-0.5 x 0.7-1.0 m standing on the floor, facing +x."""
    size = np.array([rng.uniform(0.5, 0.7), rng.uniform(0.4, 0.5), rng.uniform(0.7, 1.0)])
    return [(np.array([0.0, 0.0, size[2] / 2]), size, 0.0)], [0]


def make_moving_objects(
    count: int,
    seed: int,
    camera_phase: np.ndarray,
    path_radii: tuple[float, float],
    fps: float,
) -> list[MovingObject]:
    """``count`` objects (even k: a person, odd k: a box) for a sequence whose camera is at loop phase
    ``camera_phase`` (N,) radians per frame (increasing) on the ellipse of ``path_radii``, at ``fps`` Hz."""
    n = len(camera_phase)
    Rx, Ry = object_path_radii(path_radii)
    objects = []
    for k in range(count):
        rng = np.random.default_rng([seed, 0x3071, k])
        kind = "person" if k % 2 == 0 else "box"
        shape = make_object_shape(kind, rng)
        crossing = n * (k + 1) / (count + 1)
        phase0 = float(np.interp(crossing, np.arange(n), camera_phase)) + np.pi + np.radians(rng.uniform(-15, 15))
        rate = float(rng.uniform(*WALKING_SPEED[kind])) / (0.5 * (Rx + Ry)) / fps  # radians of phase per frame
        phase = phase0 - rate * (np.arange(n) - crossing)
        objects.append(MovingObject(kind, shape, np.stack([_pose_on_ellipse(Rx, Ry, float(p)) for p in phase])))
    return objects


def make_object_shape(kind: str, rng: np.random.Generator) -> SyntheticScene:
    """A ``person`` (1.6-1.85 m) or a ``box`` (a crate on wheels) drawn from ``rng``, in its own frame: metres, z up,
    origin on the floor under its centre, facing +x."""
    parts, materials = _person(rng) if kind == "person" else _box_shape(rng)
    return make_box_object(parts, materials, seed=int(rng.integers(1, 2**31 - 1)))


def _pose_on_ellipse(Rx: float, Ry: float, phi: float) -> np.ndarray:
    """``T_world_obj`` at phase ``phi`` of the ellipse, on the floor, facing along decreasing phase (its walk)."""
    position = np.array([Rx * np.cos(phi), Ry * np.sin(phi), 0.0])
    heading = np.array([Rx * np.sin(phi), -Ry * np.cos(phi), 0.0])
    heading /= np.linalg.norm(heading)
    R = np.stack([heading, np.cross([0.0, 0.0, 1.0], heading), [0.0, 0.0, 1.0]], axis=1)
    return make_pose(R, position)
