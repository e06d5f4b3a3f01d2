"""The train stage's budget, measured pair gap, held-back pairs and adoption rule (``recon.train.adapt``/``budget``)."""

from __future__ import annotations

import re
import time
from dataclasses import replace
from pathlib import Path

import torch

from recon.check import GeometricCheck
from recon.config import Config, FuseConfig, ModelConfig, TrainConfig
from recon.model import RegistrationModel
from recon.stages.checkpoints import SHIPPED_WEIGHTS
from recon.synthetic import SyntheticConfig, render_sequence
from recon.train.adapt import _initial_model, adapt_model, adoption_problem, overlapping_gap, training_model_config
from recon.train.budget import candidate_gaps, frame_floor_seconds, seconds_per_step
from recon.train.loop import ModelInputs, PairSampler, train
from recon.types import Sequence

SMALL = ModelConfig(image_height=48, image_width=64, encoder_width=16, subsets_test=50)


def _room(pan_deg_per_frame: float = 0.0, n_frames: int = 40) -> Sequence:
    config = SyntheticConfig(n_frames=n_frames, width=160, height=120, pan_deg_per_frame=pan_deg_per_frame)
    return render_sequence(config).to_sequence()


def test_candidate_gaps_halve_down_to_one_within_the_sequence() -> None:
    assert candidate_gaps(20, 100) == [20, 10, 5, 2, 1]
    assert candidate_gaps(20, 8) == [7, 3, 1]
    assert candidate_gaps(1, 100) == [1]


def test_the_frame_floor_is_measured_on_the_sequence_and_grows_with_the_fused_voxels() -> None:
    sequence = _room(n_frames=6)
    coarse = frame_floor_seconds(sequence, FuseConfig(voxel_size=0.05))
    fine = frame_floor_seconds(sequence, FuseConfig(voxel_size=0.005))
    assert 0 < coarse < fine


def test_timing_a_step_decodes_a_batch_of_pairs_and_leaves_the_weights_and_gradients_alone() -> None:
    sequence = _room(n_frames=8)
    torch.manual_seed(0)
    model = RegistrationModel(SMALL)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    inputs = ModelInputs([sequence], 48, 64)
    seconds = seconds_per_step(model, inputs, (0, 4), SMALL, TrainConfig(batch_size=2))
    assert seconds > 0
    assert sorted(inputs.cache) == [(0, 0), (0, 1), (0, 4), (0, 5)]  # two pairs decoded, as the loop's batch of two
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert all(p.grad is None for p in model.parameters())


def test_a_step_limit_below_the_encoders_time_is_answered_without_decoding_a_frame() -> None:
    """Whether a step fits a few ms (a short sequence's budget) is known from the encoder alone: no frame is
    decoded for it; with room for a step, the whole step is timed."""
    sequence = _room(n_frames=8)
    model = RegistrationModel(SMALL)
    inputs = ModelInputs([sequence], 48, 64)
    seconds = seconds_per_step(model, inputs, (0, 4), SMALL, TrainConfig(batch_size=2), limit=1e-9)
    assert seconds > 1e-9 and not inputs.cache
    roomy = seconds_per_step(model, inputs, (0, 4), SMALL, TrainConfig(batch_size=2), limit=60.0)
    assert roomy > 0 and len(inputs.cache) == 4  # the whole step timed, its pairs decoded


def test_a_budget_too_small_for_any_step_is_not_spent_on_timing_one(tmp_path: Path) -> None:
    """A budget left at nothing once the frames are timed trains nothing and times no step (its reason gives no
    step time); one that leaves room for the probe says how long a step took."""
    sequence = _room(n_frames=10)
    tiny = replace(Config(), train=TrainConfig(budget=1e-9, steps=1000, min_steps=1000))
    result = adapt_model(sequence, tiny, tmp_path / "tiny", None)
    assert result.steps == 0 and not result.adopted
    assert result.reason.endswith("buys fewer than 1000 steps"), result.reason
    room = replace(tiny, train=replace(tiny.train, budget=200.0))  # about 20 s: no 1000 steps, room for a probe
    probed = adapt_model(sequence, room, tmp_path / "room", None)
    assert probed.steps == 0 and re.search(r"fewer than 1000 steps of \d+\.\d+ s or more$", probed.reason), (
        probed.reason
    )


def test_a_budget_that_buys_the_steps_but_not_the_pairs_judging_them_trains_nothing(tmp_path: Path) -> None:
    """Adopting trained weights needs the gap probes and the held-back pairs evaluated before and after; a budget
    of a few seconds buys a step but not 2 x 80 such pairs, so nothing is trained (it used to train a step and then
    stop, every second of it lost)."""
    sequence = _room(n_frames=82)
    seconds = 3.0
    budget = seconds / (len(sequence) * frame_floor_seconds(sequence, Config().fuse))  # about 3 s
    config = replace(Config(), train=TrainConfig(budget=budget, steps=1, min_steps=1, frame_gap=2, val_pairs=80))
    start = time.perf_counter()
    result = adapt_model(sequence, config, tmp_path / "run", None)
    assert result.steps == 0 and not result.adopted
    assert re.search(r"fewer than 1 steps of \d+\.\d+ s or more and 166 test-time pairs of", result.reason), (
        result.reason
    )
    assert time.perf_counter() - start < seconds + 2.0


def test_the_pair_gap_follows_how_fast_the_view_changes() -> None:
    config = Config()
    mcfg = training_model_config(config.model, SHIPPED_WEIGHTS)
    model = _initial_model(mcfg, SHIPPED_WEIGHTS, 0)
    check = GeometricCheck(config.register.check)
    for pan, expected in ((0.0, 20), (4.0, 5)):  # 4 deg a frame: 20 frames apart the views share nothing
        sequence = _room(pan)
        inputs = ModelInputs([sequence], mcfg.image_height, mcfg.image_width)
        gap, rates = overlapping_gap(model, sequence, inputs, config.train, check, 0)
        assert gap == expected, rates
        assert rates[str(gap)] >= 0.5 and all(rates[str(g)] < 0.5 for g in candidate_gaps(20, 40) if g > gap)


def test_held_out_frames_are_never_in_a_training_pair() -> None:
    sequence = _room(n_frames=30)
    held = {(0, f) for f in (3, 8, 13, 20, 25)}
    sampler = PairSampler([sequence], 5, 2, held_out=held)
    triples = [t for _ in range(200) for t in sampler.sample(2, torch.Generator().manual_seed(len(held)))]
    drawn = {(s, f) for s, i, j in triples for f in (i, j)}
    assert drawn and not drawn & held
    unrestricted = PairSampler([sequence], 5, 2).sample(64, torch.Generator().manual_seed(0))
    assert {(s, f) for s, i, j in unrestricted for f in (i, j)} & held  # the same draws do use them


def test_training_stops_at_its_time_budget(tmp_path: Path) -> None:
    config = Config(model=SMALL, train=TrainConfig(steps=50, batch_size=1, frame_gap=4, device="cpu", val_every=0))
    result = train([_room(n_frames=12)], config, tmp_path / "run", max_seconds=0.0)
    assert result.steps == 1 and result.model_path.is_file()


def test_training_that_cannot_reach_its_minimum_steps_stops_at_once(tmp_path: Path) -> None:
    """A budget that buys far fewer than ``min_steps`` steps stops after the first step (its result would not be
    adopted) instead of spending the whole budget; the same budget without a minimum trains on."""
    config = Config(model=SMALL, train=TrainConfig(steps=50, batch_size=1, frame_gap=4, device="cpu", val_every=0))
    sequence = _room(n_frames=12)
    probe = time.perf_counter()
    train([sequence], config, tmp_path / "probe", max_seconds=0.0)
    budget = 4 * (time.perf_counter() - probe)  # a few steps' worth
    result = train([sequence], config, tmp_path / "short", max_seconds=budget, min_steps=1000)
    assert result.steps == 1
    unbounded = train([sequence], config, tmp_path / "long", max_seconds=budget)
    assert unbounded.steps > 1


def test_adoption_needs_steps_a_lower_loss_and_no_lower_pass_rate() -> None:
    before = {"total": 1.0, "check_pass_rate": 0.75}
    assert adoption_problem(before, {"total": 0.9, "check_pass_rate": 0.75}, 20, 20, 0.02) == ""
    assert "fitted the budget" in adoption_problem(before, {"total": 0.5, "check_pass_rate": 1.0}, 5, 20, 0.02)
    assert "loss fell by 1.0%" in adoption_problem(before, {"total": 0.99, "check_pass_rate": 1.0}, 20, 20, 0.02)
    assert "pass rate fell" in adoption_problem(before, {"total": 0.5, "check_pass_rate": 0.5}, 20, 20, 0.02)
