"""The training losses: a wrong pose costs more than the true one; ``min_agreement`` leaves it out."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from recon.config import ModelConfig
from recon.geometry import invert_pose, make_pose, so3_exp
from recon.model import RegistrationModel
from recon.model.losses import render_losses
from recon.model.network import RegistrationOutput
from recon.synthetic import SyntheticConfig, render_sequence
from recon.train.loop import ModelInputs

MODEL = ModelConfig(image_height=48, image_width=64, encoder_width=16)
GAP = 3
Pair = tuple[tuple[torch.Tensor, ...], RegistrationOutput, torch.Tensor]


@pytest.fixture(scope="module")
def pair() -> Pair:
    """(the batch of one pair, the untrained model's output on it, the pair's true T_a_b (1, 4, 4))."""
    room = render_sequence(SyntheticConfig(n_frames=GAP + 1, width=128, height=96, seed=2))
    batch = ModelInputs([room.to_sequence()], MODEL.image_height, MODEL.image_width).batch([(0, 0, GAP)], "cpu")
    torch.manual_seed(0)
    with torch.no_grad():
        out = RegistrationModel(MODEL).eval()(*batch, stage="test", generator=torch.Generator().manual_seed(0))
    truth = torch.from_numpy(invert_pose(room.poses[0]) @ room.poses[GAP])[None]
    return batch, out, truth


def _at(out: RegistrationOutput, T_a_b: torch.Tensor) -> RegistrationOutput:
    return replace(out, T_a_b=T_a_b.to(out.T_a_b.dtype))


def _stack(first: RegistrationOutput, second: RegistrationOutput) -> RegistrationOutput:
    """Two single-pair outputs as one batch of two (the correspondences are not read by the losses)."""
    fields = ("T_a_b", "points_a", "points_b", "xyz_a", "xyz_b", "valid_a", "valid_b", "corr_residual")
    return replace(first, **{f: torch.cat([getattr(first, f), getattr(second, f)]) for f in fields})


def test_a_wrong_pose_renders_worse_and_does_not_count_with_min_agreement(pair: Pair) -> None:
    batch, out, truth = pair
    off = make_pose(so3_exp(np.radians(15.0) * np.array([0.0, 1.0, 0.0])), np.array([0.3, 0.0, 0.0]))
    good, bad = _at(out, truth), _at(out, truth @ torch.from_numpy(off))
    plain_good, plain_bad = render_losses(good, *batch, MODEL), render_losses(bad, *batch, MODEL)
    assert float(plain_bad.depth) > 2 * float(plain_good.depth) and float(plain_bad.rgb) > float(plain_good.rgb)
    assert float(plain_good.counted) == float(plain_bad.counted) == 1.0

    both = tuple(torch.cat([x, x]) for x in batch)
    gated = render_losses(_stack(good, bad), *both, MODEL, min_agreement=0.5)
    assert float(gated.counted) == 0.5
    # Only the well aligned pair is left: its losses, as if it were alone in the batch.
    for name in ("rgb", "depth", "total"):
        assert float(getattr(gated, name)) == pytest.approx(float(getattr(plain_good, name)), rel=1e-5)
    assert float(render_losses(_stack(good, bad), *both, MODEL).depth) > float(plain_good.depth)
