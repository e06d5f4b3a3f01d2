"""Precision from the machine: bf16 only where the CPU computes it natively, both paths forced by config."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from recon.config import ModelConfig, load_config
from recon.errors import CheckpointError, ConfigError
from recon.io.formats.checkpoint import load_checkpoint
from recon.model import MODEL_VERSION, RegistrationModel, model_from_checkpoint, precision
from recon.model.encoder import Encoder
from recon.model.precision import CpuInfo, compute_dtype
from recon.pairwise.learned import DEFAULT_WEIGHTS, LearnedRegistration
from recon.synthetic import SyntheticConfig, render_sequence


def _fake_cpu(monkeypatch: pytest.MonkeyPatch, native: bool) -> None:
    monkeypatch.setattr(precision, "cpu_info", lambda: CpuInfo("test CPU", "AVX2", native, "fpu sse2"))


@pytest.mark.parametrize("native", [True, False])
def test_auto_is_bf16_only_where_native(monkeypatch: pytest.MonkeyPatch, native: bool) -> None:
    _fake_cpu(monkeypatch, native)
    assert compute_dtype("auto") == (torch.bfloat16 if native else torch.float32)
    assert compute_dtype("auto", "cuda") == torch.float32
    assert compute_dtype("float32") == torch.float32 and compute_dtype("bfloat16") == torch.bfloat16
    assert precision.precision_report("auto")["compute_dtype"] == ("bfloat16" if native else "float32")


def test_this_cpu_is_probed() -> None:
    info = precision.cpu_info()
    assert info.model and info.capability in ("DEFAULT", "AVX2", "AVX512", "VSX", "ZVECTOR", "SVE256", "NO AVX")
    line = precision.cpu_summary(precision.precision_report("auto"))
    assert info.model in line and "native bf16" in line


@pytest.mark.parametrize(("name", "dtype"), [("float32", torch.float32), ("bfloat16", torch.bfloat16)])
def test_encoder_computes_in_the_chosen_precision(name: str, dtype: torch.dtype) -> None:
    torch.manual_seed(0)
    encoder = Encoder(feature_dim=8, width=8, precision=name).eval()
    seen: list[torch.dtype] = []
    encoder.head.register_forward_hook(lambda _m, _i, out: seen.append(out.dtype))
    reference = Encoder(feature_dim=8, width=8, precision="float32").eval()
    reference.load_state_dict(encoder.state_dict())
    rgb = torch.rand(1, 3, 24, 32)
    with torch.no_grad():
        feats, exact = encoder(rgb), reference(rgb)
    assert seen == [dtype]
    assert feats.dtype == torch.float32  # features are always normalised in float32
    cosine = (feats * exact).sum(1)
    assert float(cosine.min()) > (0.999 if dtype == torch.bfloat16 else 0.99999)


@pytest.mark.parametrize("name", ["float32", "bfloat16"])
def test_both_precisions_register_a_pair(name: str) -> None:
    seq = render_sequence(SyntheticConfig(n_frames=12, width=128, height=96)).to_sequence()
    small = ModelConfig(image_height=48, image_width=64, min_valid_points=200, precision=name)
    result = LearnedRegistration.from_random_init(0, small).register(seq[0], seq[6])
    assert result.success, result.reason
    assert np.all(np.isfinite(result.T_a_b))


def test_renamed_key_is_read_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        assert load_config(overrides=["model.autocast_bf16=false"]).model.precision == "float32"
        assert load_config(overrides=["model.autocast_bf16=true"]).model.precision == "auto"
    assert "model.autocast_bf16 -> model.precision" in caplog.text
    with pytest.raises(ConfigError, match="model.precision"):
        load_config(overrides=["model.precision=fp8"])


def test_checkpoints_from_before_precision_still_load() -> None:
    data = load_checkpoint(DEFAULT_WEIGHTS, MODEL_VERSION)
    legacy = {**data, "model_config": {**data["model_config"], "autocast_bf16": True}}
    legacy["model_config"].pop("precision", None)
    assert model_from_checkpoint(legacy).config.precision == "auto"
    with pytest.raises(CheckpointError, match="unknown field"):
        model_from_checkpoint({**data, "model_config": {**data["model_config"], "no_such_field": 1}})
    assert isinstance(model_from_checkpoint(data), RegistrationModel)
