"""The encoder folded for inference: the same features as with its BatchNorms, which it leaves in place."""

from __future__ import annotations

import pytest
import torch

from recon.model.encoder import Encoder


@pytest.mark.parametrize("shared", [True, False])
def test_the_folded_encoder_gives_the_same_features(shared: bool) -> None:
    torch.manual_seed(0)
    encoder = Encoder(feature_dim=16, width=8, shared_blocks=shared, precision="float32")
    for _ in range(5):  # running statistics and affine parameters away from the identity
        encoder(torch.rand(2, 3, 24, 32) * 2)
    for bn in (m for m in encoder.modules() if isinstance(m, torch.nn.BatchNorm2d)):
        torch.nn.init.uniform_(bn.weight, 0.5, 2.0)
        torch.nn.init.uniform_(bn.bias, -0.5, 0.5)
    encoder.eval()
    folded = encoder.fold_batchnorm()
    rgb = torch.rand(3, 3, 24, 32)
    with torch.no_grad():
        expected, got = encoder(rgb), folded(rgb)
    assert torch.allclose(got, expected, atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in encoder.modules()) == (5 if shared else 9)
    assert (folded.stage2 is folded.stage1) == shared
