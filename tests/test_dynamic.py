"""Moving things: the pixels another registered frame sees through are found, a static room has (almost) none."""

from __future__ import annotations

from recon.dynamic import moving_pixels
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
