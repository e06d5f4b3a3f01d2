"""The inference wrapper: failure results on bad pairs, checkpoint errors, a sane result on a real pair."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import recon
from recon.check import GeometricCheck
from recon.config import CheckConfig, InputConfig, ModelConfig
from recon.errors import CheckpointError
from recon.geometry import backproject, make_pose, rotation_angle_deg, so3_exp
from recon.io.formats.checkpoint import load_checkpoint, save_checkpoint
from recon.model import MODEL_VERSION, RegistrationModel
from recon.model.augment import roll_frame
from recon.model.procrustes import refit_inliers
from recon.pairwise import learned
from recon.pairwise.learned import LearnedRegistration
from recon.stages.prepare import apply_color_registration
from recon.synthetic import SyntheticConfig, render_sequence, walkers_sequence
from recon.types import Frame, PairResult

SMALL = ModelConfig(image_height=48, image_width=64, min_valid_points=200, roll_search_test=[])


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    seq = render_sequence(SyntheticConfig(n_frames=12, width=128, height=96)).to_sequence()
    return [seq[0], seq[6]]


def _save(path: Path, model: RegistrationModel, **extra: object) -> Path:
    payload = {
        "model_version": MODEL_VERSION,
        "model_config": model.config.__dict__.copy(),
        "step": 0,
        "model": model.state_dict(),
    }
    payload.update(extra)
    return save_checkpoint(path, payload)


def test_registers_a_pair(frames: list[Frame]) -> None:
    method = LearnedRegistration.from_random_init(0, SMALL)
    result = method.register(frames[0], frames[1])
    assert result.success, result.reason
    assert np.all(np.isfinite(result.T_a_b)) and 0.0 <= result.confidence <= 1.0
    assert result.information.shape == (6, 6) and np.allclose(result.information, result.information.T)
    assert len(result.points_a) == len(result.weights) > 20
    # register_many gives the same answer (fixed subset seed per call).
    again = method.register_many([(frames[0], frames[1])])[0]
    assert np.allclose(again.T_a_b, result.T_a_b)


def test_inference_refits_the_chosen_pose_on_its_inliers(frames: list[Frame]) -> None:
    paper = LearnedRegistration.from_random_init(0, SMALL, refit_threshold_test=0.0).register(*frames)
    refit = LearnedRegistration.from_random_init(0, SMALL, refit_threshold_test=0.1).register(*frames)
    assert paper.success and refit.success
    expected = refit_inliers(
        torch.from_numpy(paper.T_a_b)[None],
        torch.from_numpy(paper.points_a)[None],
        torch.from_numpy(paper.points_b)[None],
        torch.from_numpy(paper.weights)[None],
        threshold=0.1,
    )[0].numpy()
    assert not np.allclose(refit.T_a_b, paper.T_a_b, atol=1e-9)
    assert np.allclose(refit.T_a_b, expected, atol=1e-5)


def test_inference_takes_the_ransac_pose_unless_the_papers_subsets_are_asked_for(frames: list[Frame]) -> None:
    # Without the refit the pose is the estimator's own: RANSAC maximises the very weight share the confidence reports.
    ransac, subsets = (
        LearnedRegistration.from_random_init(0, SMALL, refit_threshold_test=0.0, estimator_test=e).register(*frames)
        for e in ("ransac", "subsets")
    )
    assert ransac.success and subsets.success
    assert np.allclose(ransac.weights, subsets.weights)  # the same correspondences
    assert not np.allclose(ransac.T_a_b, subsets.T_a_b, atol=1e-6)
    assert ransac.confidence >= subsets.confidence


def test_a_second_motion_wins_where_the_depth_agrees_with_it(frames: list[Frame]) -> None:
    """A pose that follows a walker holding 60% of the correspondences, the room's 30% left out: the room's motion
    replaces it, because the rendered room's depth agrees with that one; where the gain asked for is out of reach, or
    nothing else moves, the first pose stays."""
    a, b = frames
    truth = np.linalg.inv(a.T_world_cam) @ b.T_world_cam
    rng = np.random.default_rng(0)
    points, _ = backproject(b.depth, b.intrinsics)
    pb = points[rng.choice(len(points), 400, replace=False)]
    walker = truth @ make_pose(so3_exp(np.array([0.0, 0.2, 0.0])), np.array([0.3, 0.0, 0.1]))
    pa = np.concatenate([pb[:240] @ walker[:3, :3].T + walker[:3, 3], pb[240:] @ truth[:3, :3].T + truth[:3, 3]])
    pa[360:] += rng.normal(0.0, 0.5, (40, 3))  # wrong matches
    first = PairResult(walker, True, 0.6, np.eye(6), points_a=pa, points_b=pb, weights=np.ones(400))

    def chosen(gain: float, result: PairResult = first) -> np.ndarray:
        method = LearnedRegistration.from_random_init(0, SMALL, second_motion_gain=gain)
        return method._second_motion(result, a, b).T_a_b

    assert np.linalg.norm(chosen(0.05)[:3, 3] - truth[:3, 3]) < 0.01
    np.testing.assert_array_equal(chosen(1.0), walker)
    still = PairResult(walker, True, 0.9, np.eye(6), points_a=pa[:240], points_b=pb[:240], weights=np.ones(240))
    np.testing.assert_array_equal(chosen(0.05, still), walker)


def test_the_second_motion_is_judged_by_the_surface_not_the_pixels(shared_data: Path) -> None:
    """Real frames 370 and 375 of RedKitchen with the robustness benchmark's walkers drawn in: a crate-carrying
    walker 1-2 m away covers a quarter of the view and moves 18 cm, the camera 3 cm. RANSAC's pose follows the walker
    (most of the matches are on their texture) and, sliding along the table, more of b's depth pixels agree with it
    than with the room's pose; by the surface the pixels see, the room's pose holds more, and it is the one taken."""
    kitchen, _ = apply_color_registration(recon.open_sequence(shared_data / "7scenes-redkitchen"), InputConfig())
    walked = walkers_sequence(kitchen, count=7, seed=0)
    a, b = walked[370], walked[375]
    truth = np.linalg.inv(a.T_world_cam) @ b.T_world_cam
    first = LearnedRegistration(second_motion_gain=0.0).register(a, b)
    chosen = LearnedRegistration().register(a, b)
    assert first.success and chosen.success
    assert np.linalg.norm(first.T_a_b[:3, 3] - truth[:3, 3]) > 0.1
    assert np.linalg.norm(chosen.T_a_b[:3, 3] - truth[:3, 3]) < 0.03
    check = GeometricCheck(CheckConfig())
    assert check.overlap_gain(a, b, chosen.T_a_b, first.T_a_b) < 0.0
    assert check.overlap_gain(a, b, chosen.T_a_b, first.T_a_b, by_area=True) > 0.05


def test_too_few_valid_points_fails_cleanly(frames: list[Frame]) -> None:
    method = LearnedRegistration.from_random_init(0, SMALL)
    empty = Frame(1, 0.0, frames[1].color, np.zeros_like(frames[1].depth), frames[1].intrinsics)
    nan = Frame(2, 0.0, frames[1].color, np.full_like(frames[1].depth, np.nan), frames[1].intrinsics)
    for bad in (empty, nan):
        result = method.register(frames[0], bad)
        assert not result.success and "too few valid depth" in result.reason
        assert np.array_equal(result.T_a_b, np.eye(4))


def test_checkpoint_round_trip(tmp_path: Path, frames: list[Frame]) -> None:
    torch.manual_seed(3)
    model = RegistrationModel(SMALL)
    path = _save(tmp_path / "m.pt", model)
    loaded = LearnedRegistration(path)
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.model.state_dict()[k])
    direct = LearnedRegistration.from_random_init(3, SMALL).register(frames[0], frames[1])
    assert np.allclose(loaded.register(frames[0], frames[1]).T_a_b, direct.T_a_b)


def test_bad_checkpoints_raise_checkpoint_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = RegistrationModel(SMALL)
    wrong = _save(tmp_path / "v.pt", model)
    data = torch.load(wrong, weights_only=True)
    data["model_version"] = MODEL_VERSION + 1
    torch.save(data, wrong)
    with pytest.raises(CheckpointError, match="model version"):
        LearnedRegistration(wrong)
    corrupt = tmp_path / "c.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(corrupt)
    other_arch = _save(tmp_path / "a.pt", RegistrationModel(ModelConfig(encoder_width=8)))
    data = torch.load(other_arch, weights_only=True)
    data["model_config"]["encoder_width"] = 16  # config says 16, weights are 8 wide
    torch.save(data, other_arch)
    with pytest.raises(CheckpointError, match="do not fit"):
        LearnedRegistration(other_arch)
    monkeypatch.setattr(learned, "DEFAULT_WEIGHTS", tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="no shipped weights"):
        LearnedRegistration()


def test_registered_by_name() -> None:
    from recon.pairwise import make_method

    method = make_method("learned", random_init=True, config=SMALL)
    assert method.name == "learned"


def test_each_frame_is_encoded_once_and_the_poses_do_not_change() -> None:
    seq = render_sequence(SyntheticConfig(n_frames=12, width=128, height=96)).to_sequence()
    f0, f1, f2 = seq[0], seq[3], seq[6]
    pairs = [(f0, f1), (f1, f2), (f0, f2)]
    cached = LearnedRegistration.from_random_init(0, SMALL)
    encoded: list[int] = []
    cached.encoder.register_forward_hook(lambda _m, inputs, _o: encoded.append(len(inputs[0])))
    together = cached.register_many(pairs)
    assert sum(encoded) == 3  # three frames, three encodings, for six views
    for (a, b), result in zip(pairs, together, strict=True):
        alone = LearnedRegistration.from_random_init(0, SMALL).register(a, b)  # a fresh cache for each pair
        np.testing.assert_allclose(result.T_a_b, alone.T_a_b, atol=1e-5)
    cached.register(f0, f1)
    assert sum(encoded) == 3  # both frames still cached
    cached.register(seq[0], f1)  # the same frame decoded again is another image: encoded again
    assert sum(encoded) == 4


def test_a_cached_image_paired_with_other_depth_is_registered_with_that_depth() -> None:
    """The cache keeps a frame's resized depth with its features: an image reused with other depth (a stage masking or
    rescaling it) must not be registered with the cached depth, though its features are reused."""
    seq = render_sequence(SyntheticConfig(n_frames=12, width=128, height=96)).to_sequence()
    a, b = seq[0], seq[3]
    b_far = Frame(b.index, b.timestamp, b.color, b.depth * 1.5, b.intrinsics)
    method = LearnedRegistration.from_random_init(0, SMALL)
    encoded: list[int] = []
    method.encoder.register_forward_hook(lambda _m, inputs, _o: encoded.append(len(inputs[0])))
    near = method.register(a, b)
    far = method.register(a, b_far)
    assert sum(encoded) == 2  # b's image is encoded once for both depths
    fresh = LearnedRegistration.from_random_init(0, SMALL).register(a, b_far)
    np.testing.assert_allclose(far.T_a_b, fresh.T_a_b, atol=1e-5)
    assert np.linalg.norm(far.T_a_b[:3, 3] - near.T_a_b[:3, 3]) > 1e-3  # the scaled depth moved the pose


def test_the_roll_search_recovers_a_pair_rolled_by_sixty_degrees_and_runs_only_where_unsure(
    frames: list[Frame],
) -> None:
    """View b rolled by 60 degrees in-plane: the shipped encoder (trained on upright video) matches it poorly, the
    roll search (b rolled back by 45 degrees among its hypotheses) finds the pose; the roll is composed out of it.
    The default searches only below a confidence of ``roll_search_below``: not the upright pair."""
    a, b = frames[0], roll_frame(frames[1], 60.0)
    truth = np.linalg.inv(a.T_world_cam) @ b.T_world_cam
    plain = LearnedRegistration(roll_search_test=[]).register(a, b)
    method = LearnedRegistration()
    encoded: list[int] = []
    method.encoder.register_forward_hook(lambda _m, inputs, _o: encoded.append(len(inputs[0])))
    upright = method.register(a, frames[1])
    assert upright.confidence >= method.config.roll_search_below and sum(encoded) == 2  # both frames, no search
    searched = method.register(a, b)
    assert sum(encoded) == 2 + 1 + len(method.config.roll_search_test)  # a cached; b; b at each search angle
    assert plain.confidence < method.config.roll_search_below < searched.confidence
    error = rotation_angle_deg(searched.T_a_b[:3, :3] @ truth[:3, :3].T)
    plain_error = rotation_angle_deg(plain.T_a_b[:3, :3] @ truth[:3, :3].T) if plain.success else 180.0
    assert error < 2.0 and error < plain_error
    assert np.linalg.norm(searched.T_a_b[:3, 3] - truth[:3, 3]) < 0.03


def test_an_unsure_rolled_pose_never_replaces_the_first(frames: list[Frame]) -> None:
    """With a floor no pose can reach, the pair is searched and none of its rolled poses is taken, not even the right
    one of a pair rolled by 60 degrees (more confident than its first)."""
    a, b = frames[0], roll_frame(frames[1], 60.0)
    plain = LearnedRegistration(roll_search_test=[]).register(a, b)
    searched = LearnedRegistration(roll_search_below=1.5, roll_search_accept=1.5).register(a, b)
    np.testing.assert_array_equal(searched.T_a_b, plain.T_a_b)
