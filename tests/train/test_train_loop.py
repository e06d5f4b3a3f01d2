"""Training: lowers the loss with an accurate pose, resumes bit-identically, refuses short sequences."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from recon.config import Config, ModelConfig, TrainConfig
from recon.errors import ReconError
from recon.io.formats.checkpoint import load_checkpoint
from recon.model import RegistrationModel
from recon.synthetic import SyntheticConfig, render_sequence
from recon.train.loop import ModelInputs, _validation_pairs, augment, train, validate
from recon.types import Sequence

MODEL = ModelConfig(image_height=48, image_width=64, encoder_width=16, subsets_test=50)


@pytest.fixture(scope="module")
def sequence() -> Sequence:
    return render_sequence(SyntheticConfig(n_frames=40, width=128, height=96, seed=1)).to_sequence()


def _config(steps: int, **train: object) -> Config:
    options = dict(batch_size=2, lr=1e-3, frame_gap=4, device="cpu", log_every=1, val_every=0, checkpoint_every=3)
    options.update(train)
    return Config(model=MODEL, train=TrainConfig(steps=steps, **options))


def _losses(out: Path) -> list[float]:
    return [r["total"] for r in map(json.loads, (out / "log.jsonl").read_text().splitlines()) if "total" in r]


def test_short_run_lowers_loss_keeps_pose_accurate(sequence: Sequence, tmp_path: Path) -> None:
    config = _config(80, val_every=80, val_pairs=8)
    # The untrained network (the same seeded initialisation) on the same validation pairs.
    torch.manual_seed(config.train.seed)
    pairs = _validation_pairs([sequence], config.train.frame_gap, 8)
    before = validate(RegistrationModel(MODEL), [sequence], pairs, torch.device("cpu"))
    result = train([sequence], config, tmp_path / "run", val_sequences=[sequence])
    losses = _losses(tmp_path / "run")
    assert np.mean(losses[-10:]) < 0.9 * np.mean(losses[:10])
    assert result.last_validation is not None
    # The untrained net (BatchNorm in eval mode) is already at a few mm on this easy synthetic scene, and
    # 80 steps do not beat it (the feasibility run needed 2,000+ steps on real data); what a short run
    # must show is a lower loss and a pose that stays accurate.
    assert before["val_trans_m_median"] < 0.02
    assert result.last_validation["val_trans_m_median"] < 0.02
    assert result.last_validation["val_rot_deg_median"] < 2.0
    assert (tmp_path / "run" / "curves.png").stat().st_size > 0
    saved = load_checkpoint(result.model_path)
    assert saved["step"] == 80 and saved["data"][0]["name"] == sequence.name


def test_resume_matches_uninterrupted(sequence: Sequence, tmp_path: Path) -> None:
    full = train([sequence], _config(6), tmp_path / "full")
    train([sequence], _config(3), tmp_path / "split")
    resumed = train([sequence], _config(6), tmp_path / "split")
    assert resumed.steps == 6
    a = load_checkpoint(full.model_path)["model"]
    b = load_checkpoint(resumed.model_path)["model"]
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert _losses(tmp_path / "full") == _losses(tmp_path / "split")


def test_sequence_shorter_than_gap(sequence: Sequence, tmp_path: Path) -> None:
    short = sequence.select(range(4))
    with pytest.raises(ReconError, match="too short for pairs 4 frames apart"):
        train([short], _config(2), tmp_path / "short")


def test_fine_tuning_records_its_lineage(sequence: Sequence, tmp_path: Path) -> None:
    first = train([sequence], _config(2), tmp_path / "first")
    second = train([sequence], _config(2, lr=1e-4), tmp_path / "second", init_checkpoint=first.model_path)
    saved = load_checkpoint(second.model_path)
    assert load_checkpoint(first.model_path)["init"] is None
    assert saved["init"]["path"] == str(first.model_path)
    assert saved["init"]["train_config"]["lr"] == 1e-3 and saved["train_config"]["lr"] == 1e-4
    assert saved["init"]["data"][0]["name"] == sequence.name
    # A resumed fine-tuning run keeps the record.
    third = train([sequence], _config(3, lr=1e-4), tmp_path / "second", init_checkpoint=first.model_path)
    assert load_checkpoint(third.model_path)["init"]["path"] == str(first.model_path)


def test_augmentations_roll_both_copies_of_b_and_jitter_only_what_the_model_sees() -> None:
    sequence = render_sequence(SyntheticConfig(n_frames=6, width=160, height=120)).to_sequence()
    batch = ModelInputs([sequence], 48, 64).batch([(0, 0, 3), (0, 1, 4)], torch.device("cpu"))
    generator = torch.Generator().manual_seed(0)
    state = generator.get_state()
    clean, seen = augment(batch, TrainConfig(), generator)
    assert all(c is b and s is b for c, s, b in zip(clean, seen, batch, strict=True))
    assert torch.equal(generator.get_state(), state)  # nothing drawn: runs without augmentation are unchanged
    clean, seen = augment(batch, TrainConfig(roll_deg=60.0, photometric=0.3, blur_probability=1.0), generator)
    assert torch.equal(clean[0], batch[0]) and torch.equal(clean[1], batch[1])  # view a as recorded
    assert not torch.equal(clean[4], batch[4]) and torch.equal(seen[4], clean[4])  # b rolled for both
    assert not torch.equal(seen[0], clean[0]) and not torch.equal(seen[3], clean[3])  # colours: the model's only
