"""Moving things: the pixels another registered frame sees through are found, a static room has (almost) none; the
same for ghosts in a mesh."""

from __future__ import annotations

import numpy as np

from recon.dynamic import depth_view, ghost_vertices, moving_pixels
from recon.geometry import backproject, transform_points
from recon.synthetic import SyntheticConfig, render_sequence


def test_a_crossing_object_is_seen_through_and_the_static_room_is_not() -> None:
    moving = render_sequence(SyntheticConfig(n_frames=21, width=160, height=120, moving_objects=2, seed=2))
    static = render_sequence(SyntheticConfig(n_frames=21, width=160, height=120, seed=2))
    seq, still = moving.to_sequence(), static.to_sequence()
    k, others = 10, (0, 20)
    found = moving_pixels(seq[k], moving.poses[k], [(seq[o], moving.poses[o]) for o in others])
    # Ground truth: where the moving render is nearer than the static one, an object stands in front of the room.
    objects = (moving.depths[k] > 0) & (moving.depths[k] < static.depths[k] - 0.05)
    assert objects.sum() > 200, "the scenario needs an object in view"
    assert found[objects].mean() > 0.5  # most of the object is found (62% here) ...
    assert found[~objects & (moving.depths[k] > 0)].mean() < 0.03  # ... and little of the room around it
    quiet = moving_pixels(still[k], static.poses[k], [(still[o], static.poses[o]) for o in others])
    assert quiet.mean() < 0.01


def test_a_ghost_in_the_mesh_is_seen_through_by_most_views_and_the_room_is_not() -> None:
    """Points of the crossing object as frame 20 saw it (what a missed mask would fuse) are seen through by a third
    or more of the views of the sequence (those near frame 20 still show the object there); points of the static room,
    silhouettes included, by almost none."""
    moving = render_sequence(SyntheticConfig(n_frames=41, width=160, height=120, moving_objects=2, seed=2))
    static = render_sequence(SyntheticConfig(n_frames=41, width=160, height=120, seed=2))
    seq = moving.to_sequence()
    k = 20
    objects = (moving.depths[k] > 0) & (moving.depths[k] < static.depths[k] - 0.05)
    assert objects.sum() > 200, "the scenario needs an object in view"
    ghost = transform_points(moving.poses[k], backproject(np.where(objects, moving.depths[k], 0), seq.intrinsics)[0])
    room = transform_points(static.poses[k], backproject(static.depths[k], seq.intrinsics, 2)[0])
    views = [depth_view(seq[n], moving.poses[n], columns=80) for n in range(0, 41, 4)]
    assert views[0][0].shape == (60, 80)
    assert ghost_vertices(ghost, views).mean() > 0.7  # 77% here; 48% at a share of a half
    assert ghost_vertices(room, views).mean() < 0.01
