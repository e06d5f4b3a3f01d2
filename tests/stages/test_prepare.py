"""The prepare stage (recon.stages.prepare): colour-to-depth registration on input, given or fitted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from recon.config import Config, load_config
from recon.errors import ConfigError
from recon.stages.prepare import prepare_sequence
from recon.synthetic import SyntheticConfig, render_sequence


def config(*overrides: str) -> Config:
    return load_config(overrides=list(overrides))


def test_unregistered_kinect_colour_is_registered_on_input(shared_data: Path) -> None:
    kitchen = shared_data / "7scenes-redkitchen"
    raw = prepare_sequence(kitchen, config("input.color_registration=off"))
    assert raw.color_registration is None
    prepared = prepare_sequence(kitchen, config())
    assert prepared.color_registration["applied"] is True and prepared.color_registration["scale"] < 0.95
    raw_frame, frame = raw.sequence[0], prepared.sequence[0]
    assert frame.color.shape == raw_frame.color.shape and not np.array_equal(frame.color, raw_frame.color)
    np.testing.assert_array_equal(frame.depth, raw_frame.depth)


def test_given_colour_registration_and_a_malformed_one() -> None:
    rendered = render_sequence(SyntheticConfig(n_frames=4, width=160, height=120))
    sequence, colors = rendered.to_sequence(), rendered.colors
    given = prepare_sequence(sequence, config("input.color_registration=0.9,6,-4,0"))
    assert given.color_registration == {"given": True, "scale": 0.9, "shift_x": 6.0, "shift_y": -4.0, "baseline_x": 0.0}
    assert not np.array_equal(given.sequence[1].color, colors[1])
    with pytest.raises(ConfigError, match="input.color_registration"):
        prepare_sequence(sequence, config("input.color_registration=0.9,six"))
