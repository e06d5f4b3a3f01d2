"""Loop closures: candidates by appearance and proximity, verification by registration and depth overlap.

The synthetic loop advances 2.7 deg per frame, so it closes after 133.3 frames: frame i + 133 revisits
frame i 0.9 deg later along the path (never the identical image), for i in 0 .. 26 of 160 frames.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from recon.check import depth_overlap
from recon.config import LoopConfig, load_config
from recon.descriptors import appearance_descriptor, appearance_descriptors, normalize_descriptors
from recon.errors import ConfigError
from recon.geometry import invert_pose, make_pose, relative_pose, rotation_angle_deg, so3_exp
from recon.pairwise import make_method
from recon.stages.loops import detect_loops, loops_need_fallback
from recon.stages.loops.candidates import LoopCandidate, candidate_budget, find_candidates, score_candidates
from recon.stages.loops.verify import verify_candidates
from recon.stages.register import RegisterResult
from recon.synthetic import SyntheticConfig, SyntheticSequence, render_sequence
from recon.types import Frame, PairResult, Sequence

DEG_PER_FRAME = 2.7
N_FRAMES = 160
REVISITED = range(0, 27)  # frames i whose revisit i + 133 is in the sequence
GAP = 30
"""Frames (every one a keyframe here) between a loop's keyframes: the orbit's neighbours within 0.5 m are closer."""


@pytest.fixture(scope="module")
def loop() -> SyntheticSequence:
    """160 frames at 160 x 120 of one loop and a bit (about 2.5 s to render)."""
    return render_sequence(SyntheticConfig(n_frames=N_FRAMES, width=160, height=120, deg_per_frame=DEG_PER_FRAME))


@pytest.fixture(scope="module")
def sequence(loop: SyntheticSequence) -> Sequence:
    return loop.to_sequence()


@pytest.fixture(scope="module")
def descriptors(loop: SyntheticSequence) -> np.ndarray:
    return appearance_descriptors(loop.colors)


def phase_gap_deg(i: int, j: int) -> float:
    """Degrees between the loop phases of frames i and j, modulo the loop (0 for a perfect revisit)."""
    d = (DEG_PER_FRAME * (j - i)) % 360.0
    return min(d, 360.0 - d)


def covered(pairs: list[tuple[int, int]], max_phase_deg: float = 5.0) -> set[int]:
    """Revisited frames i with a candidate (i, j) at most ``max_phase_deg`` from a perfect revisit."""
    return {i for i, j in pairs if i in REVISITED and phase_gap_deg(i, j) <= max_phase_deg}


def pose_error(T: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two relative poses."""
    d = invert_pose(T_gt) @ T
    return float(np.linalg.norm(d[:3, 3])), float(rotation_angle_deg(d[:3, :3]))


@dataclass
class FixedPose:
    """A pairwise method that always answers ``T_a_b`` with full confidence (a confidently wrong method)."""

    T_a_b: np.ndarray
    information: np.ndarray
    name: str = "fixed"

    def register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        return PairResult(T_a_b=self.T_a_b.copy(), success=True, confidence=1.0, information=self.information)


# ------------------------------------------------------------------------------------------------ config


def test_loop_config_is_a_config_section() -> None:
    config = load_config(overrides=["loops.min_keyframe_gap=50"])
    assert isinstance(config.loops, LoopConfig)
    assert config.loops.min_keyframe_gap == 50 and LoopConfig().enabled
    with pytest.raises(ConfigError, match="proximity_rank"):
        load_config(overrides=["loops.proximity_rank=nearest"])
    with pytest.raises(ConfigError, match="fallback"):
        load_config(overrides=["loops.fallback=sometimes"])


def test_loops_fall_back_for_a_keyframe_only_recording_not_for_video() -> None:
    """``auto``: the register stage's fallback verifies loops too where the frames are 0.1 s apart or more (median:
    a keyframe-only capture, ~0.7 s), not for 30 fps video, nor for one frame; ``always`` and ``never`` force it."""
    video, every_5th, keyframes = np.arange(50) / 30.0, np.arange(50) / 6.0, np.arange(50) * 0.7
    stuttering = np.sort(np.r_[np.arange(20) / 30.0, 10 + np.arange(5)])  # a pause or two in 30 fps video
    assert not loops_need_fallback(video, "auto") and loops_need_fallback(keyframes, "auto")
    assert loops_need_fallback(every_5th, "auto") and not loops_need_fallback(video[::2], "auto")
    assert not loops_need_fallback(stuttering, "auto") and not loops_need_fallback(np.zeros(1), "auto")
    assert loops_need_fallback(video, "always") and not loops_need_fallback(keyframes, "never")


# ------------------------------------------------------------------------------------------- descriptors


def test_appearance_descriptor_is_unit_float32_and_exposure_tolerant(loop: SyntheticSequence) -> None:
    d = appearance_descriptor(loop.colors[0])
    assert d.dtype == np.float32 and d.ndim == 1
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-5)
    frame = Frame(0, 0.0, loop.colors[0], loop.depths[0], loop.intrinsics)
    np.testing.assert_array_equal(appearance_descriptor(frame), d)
    darker = (loop.colors[0].astype(np.float32) * 0.8).astype(np.uint8)
    assert float(appearance_descriptor(darker) @ d) > 0.97
    with pytest.raises(ValueError):
        appearance_descriptor(loop.depths[0])


def test_normalize_descriptors_accepts_any_features() -> None:
    raw = np.array([[3.0, 4.0], [0.0, 0.0]])
    out = normalize_descriptors(raw)
    np.testing.assert_allclose(out, [[0.6, 0.8], [0.0, 0.0]], atol=1e-6)
    assert out.dtype == np.float32


def test_revisits_are_most_similar_in_appearance(descriptors: np.ndarray) -> None:
    sim = descriptors @ descriptors.T
    for i in REVISITED:
        far = np.abs(np.arange(N_FRAMES) - i) >= 30
        best = int(np.argmax(np.where(far, sim[i], -np.inf)))
        assert phase_gap_deg(i, best) <= 5.0, (i, best)


# -------------------------------------------------------------------------------------------- candidates


def test_candidates_by_proximity_in_ground_truth(loop: SyntheticSequence) -> None:
    config = LoopConfig(max_candidates=0, min_keyframe_gap=GAP)
    pairs = find_candidates(None, loop.poses, None, config)
    assert pairs and all(i < j and j - i >= GAP for i, j in pairs)
    assert all(phase_gap_deg(i, j) <= 30.0 for i, j in pairs)  # 0.5 m along the 1.35 x 1.05 m ellipse
    assert covered(pairs) == set(REVISITED)
    assert len(set(pairs)) == len(pairs)


def test_candidates_by_appearance(descriptors: np.ndarray) -> None:
    pairs = find_candidates(descriptors, None, None, LoopConfig(max_candidates=0, min_keyframe_gap=GAP))
    assert pairs and all(phase_gap_deg(i, j) <= 10.0 for i, j in pairs)
    assert covered(pairs) == set(REVISITED)


def test_appearance_finds_loops_that_drift_hides(loop: SyntheticSequence, descriptors: np.ndarray) -> None:
    """With an estimate drifting upwards (0.9 m over the sequence) proximity finds no revisit; appearance does."""
    drift = np.stack([make_pose(np.eye(3), [0.0, 0.0, 0.9 * k / N_FRAMES]) for k in range(N_FRAMES)])
    drifted = drift @ loop.poses
    config = LoopConfig(max_candidates=40, min_keyframe_gap=GAP)
    assert covered(find_candidates(None, drifted, None, config)) == set()
    scored = score_candidates(descriptors, drifted, None, config)
    assert len(scored) <= 40
    assert len(covered([(c.i, c.j) for c in scored])) >= 20
    assert {c.source for c in scored} <= {"appearance", "proximity", "both"}


def test_candidate_rules_gap_dedup_cap_and_ids() -> None:
    """Toy descriptors: keyframes 0 and 5 look alike, so do 1 and 6; ids are frame indices 0, 10, 20, ... The gap
    counts keyframes, so a keyframe per frame gives the same pairs."""
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(8, 16))
    desc[5], desc[6] = desc[0] + 0.01, desc[1] + 0.01
    ids = 10 * np.arange(8)
    config = LoopConfig(min_keyframe_gap=3, appearance_top_k=2, appearance_min_similarity=0.9)
    assert sorted(find_candidates(desc, None, ids, config)) == [(0, 50), (10, 60)]
    assert sorted(find_candidates(desc, None, ids // 10, config)) == [(0, 5), (1, 6)]
    assert find_candidates(desc, None, ids, replace(config, min_keyframe_gap=6)) == []
    assert len(find_candidates(desc, None, ids, replace(config, max_candidates=1))) == 1
    # Proximity: keyframes 0 and 7 at the same place and heading; 3 at the same place looking backwards.
    poses = np.stack([make_pose(np.eye(3), [k, 0.0, 0.0]) for k in range(8)])
    poses[7, :3, 3] = [0.1, 0.0, 0.0]
    poses[3] = make_pose(so3_exp([0.0, np.pi, 0.0]), [0.05, 0.0, 0.0])
    assert find_candidates(None, poses, ids, config) == [(0, 70)]
    with pytest.raises(ValueError, match="disagree"):
        find_candidates(desc, poses[:5], ids, config)


def test_the_candidate_budget_follows_the_number_of_keyframes(loop: SyntheticSequence) -> None:
    """Half a candidate per keyframe by default, within ``max_candidates``; the best-ranked ones are kept."""
    every = find_candidates(None, loop.poses, None, LoopConfig(max_candidates=0))
    n = len(loop.poses)
    assert len(every) > n // 2  # enough revisits for the budget to bite
    assert candidate_budget(n, LoopConfig()) == min(200, int(np.ceil(n / 2)))
    budgeted = find_candidates(None, loop.poses, None, LoopConfig())
    assert budgeted == every[: candidate_budget(n, LoopConfig())]
    assert len(find_candidates(None, loop.poses, None, LoopConfig(candidates_per_keyframe=0))) == min(200, len(every))
    assert candidate_budget(3, LoopConfig()) == 2 and candidate_budget(1000, LoopConfig()) == 200


def test_proximity_rank_prefers_long_excursions_under_drift() -> None:
    """Keyframes (frame ids) 0 and 100 are 0.3 m apart, 50 and 80 only 0.2 m: nearest first puts the short
    revisit first; by drift (distance / sqrt(gap): 0.030 vs 0.037) the return after 100 frames comes first."""
    ids = np.array([0, 50, 80, 100])
    centres = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [2.2, 0.0, 0.0], [0.3, 0.0, 0.0]]
    poses = np.stack([make_pose(np.eye(3), c) for c in centres])
    config = LoopConfig(appearance_top_k=0, min_keyframe_gap=1, proximity_radius=0.5)
    assert find_candidates(None, poses, ids, replace(config, proximity_rank="distance")) == [(50, 80), (0, 100)]
    assert find_candidates(None, poses, ids, replace(config, proximity_rank="drift")) == [(0, 100), (50, 80)]


# ------------------------------------------------------------------------------------------ depth overlap


def test_depth_overlap_identical_and_wrong(loop: SyntheticSequence, sequence: Sequence) -> None:
    frame = sequence[0]
    same = depth_overlap(frame, frame, np.eye(4))
    assert same.overlap > 0.99 and same.residual < 1e-6 and same.n_agree == same.n_points
    revisit = depth_overlap(sequence[0], sequence[133], relative_pose(loop.poses[0], loop.poses[133]))
    assert revisit.overlap > 0.9 and revisit.residual < 0.01
    wrong_rotation = make_pose(so3_exp([0.0, np.radians(25.0), 0.0]), [0.0, 0.0, 0.0])
    assert depth_overlap(frame, frame, wrong_rotation).overlap < 0.3
    assert depth_overlap(frame, frame, make_pose(np.eye(3), [0.0, 0.0, 0.3])).overlap < 0.3
    opposite = depth_overlap(sequence[0], sequence[67], relative_pose(loop.poses[0], loop.poses[67]))
    assert opposite.overlap < 0.2  # the true pose, but the views share only some floor
    empty = replace(frame, depth=np.zeros_like(frame.depth))
    assert depth_overlap(frame, empty, np.eye(4)).overlap == 0.0


# ------------------------------------------------------------------------------------------- verification


def test_verify_accepts_true_loops_and_rejects_a_planted_one(
    loop: SyntheticSequence, sequence: Sequence, descriptors: np.ndarray
) -> None:
    config = LoopConfig(max_candidates=6)
    candidates = score_candidates(descriptors, loop.poses, None, config)
    planted = LoopCandidate(0, 67, "planted")  # facing the opposite walls
    edges = verify_candidates(sequence, [*candidates, planted], make_method("sift-refit"), loop.poses, config)
    assert [(e.i, e.j) for e in edges] == [(c.i, c.j) for c in candidates] + [(0, 67)]
    true_loops, wrong = edges[:-1], edges[-1]
    assert all(e.accepted for e in true_loops), [e.reason for e in true_loops]
    for e in true_loops:
        dt, dr = pose_error(e.T_i_j, relative_pose(loop.poses[e.i], loop.poses[e.j]))
        assert dt < 0.01 and dr < 0.5, (e.i, e.j, dt, dr)
        assert e.overlap > 0.8 and e.residual < 0.01 and e.confidence > 0.5 and e.reason == ""
        assert e.estimate_translation < 0.01  # the estimate is the ground truth here
        assert np.linalg.eigvalsh(e.information)[0] > 0
    assert not wrong.accepted and wrong.reason and wrong.source == "planted"
    assert np.isfinite(wrong.T_i_j).all()
    assert {"i", "j", "accepted", "reason", "overlap", "residual", "confidence", "seconds"} <= set(wrong.summary())


def test_verify_rejects_a_confident_wrong_pose(loop: SyntheticSequence, sequence: Sequence) -> None:
    """A method that claims every pair is at the identity with full confidence: only overlap can tell."""
    method = FixedPose(np.eye(4), np.eye(6) * 1e4)
    config = LoopConfig()
    edges = verify_candidates(sequence.__getitem__, [(0, 67), (10, 50), (0, 133)], method, None, config)
    assert not edges[0].accepted and "overlap" in edges[0].reason
    assert not edges[1].accepted and "overlap" in edges[1].reason
    assert edges[2].accepted  # frames 0 and 133 are 0.9 deg and 2 cm apart: the identity is close enough
    assert np.isnan(edges[2].estimate_translation)  # no estimate given


def test_verify_falls_back_to_overlap_information(loop: SyntheticSequence, sequence: Sequence) -> None:
    T = relative_pose(loop.poses[0], loop.poses[133])
    (edge,) = verify_candidates(sequence, [(0, 133)], FixedPose(T, np.zeros((6, 6))), None, LoopConfig())
    assert edge.accepted
    assert np.allclose(edge.information, edge.information.T) and np.linalg.eigvalsh(edge.information)[0] > 0


def test_verify_checks_the_estimate_only_when_asked(loop: SyntheticSequence, sequence: Sequence) -> None:
    T = relative_pose(loop.poses[0], loop.poses[133])
    method = FixedPose(T, np.eye(6))
    ids = np.array([0, 133])
    shifted = loop.poses[[0, 133]].copy()
    shifted[1, :3, 3] += [0.5, 0.0, 0.0]  # the estimate has drifted by 0.5 m
    (free,) = verify_candidates(sequence, [(0, 133)], method, shifted, LoopConfig(), keyframe_ids=ids)
    assert free.accepted and free.estimate_translation == pytest.approx(0.5, abs=1e-6)
    strict = LoopConfig(max_estimate_translation=0.2)
    (gated,) = verify_candidates(sequence, [(0, 133)], method, shifted, strict, keyframe_ids=ids)
    assert not gated.accepted and "estimate" in gated.reason


def test_verify_reports_failed_registrations(sequence: Sequence) -> None:
    class Failing:
        name = "failing"

        def register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
            return PairResult.failed("no luck")

    progress: list[tuple[int, int]] = []
    edges = verify_candidates(
        sequence,
        [(0, 40), (1, 41)],
        Failing(),
        None,
        LoopConfig(batch_size=1),
        progress=lambda k, n: progress.append((k, n)),
    )
    assert [e.accepted for e in edges] == [False, False]
    assert edges[0].reason == "registration failed: no luck" and np.array_equal(edges[0].T_i_j, np.eye(4))
    assert progress == [(1, 2), (2, 2)]


def test_verify_refines_the_estimate_first(loop: SyntheticSequence, sequence: Sequence) -> None:
    """A refined method whose base always fails: the loop is found by refining the estimate's relative pose (here
    the true one, moved 4 cm and 2 deg as drift would), without asking the base method; an estimate beyond the
    refinement's reach, or the estimate not used, leaves the pair to the method."""
    from recon.config import RegisterConfig
    from recon.pairwise.refined import RefinedRegistration

    class Failing:
        name = "failing"
        asked = 0

        def register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
            Failing.asked += 1
            return PairResult.failed("no luck")

    truth = relative_pose(loop.poses[0], loop.poses[133])
    drifted = loop.poses[[0, 133]].copy()
    drifted[1] = drifted[1] @ make_pose(so3_exp(np.radians(2.0) * np.array([0.0, 1.0, 0.0])), np.zeros(3))
    drifted[1, :3, 3] += [0.04, 0.0, 0.0]
    ids = np.array([0, 133])
    method = RefinedRegistration(Failing(), RegisterConfig())
    (guessed,) = verify_candidates(sequence, [(0, 133)], method, drifted, LoopConfig(), keyframe_ids=ids)
    assert guessed.accepted, guessed.reason
    dt, dr = pose_error(guessed.T_i_j, truth)
    assert dt < 0.005 and dr < 0.3, (dt, dr)
    assert guessed.estimate_translation > 0.02  # it corrects the drifted estimate
    assert guessed.method == "motion guess" and guessed.refined and Failing.asked == 0
    far = drifted.copy()
    far[1, :3, 3] += [0.5, 0.0, 0.0]  # beyond register.refine.guess_max_translation
    (lost,) = verify_candidates(sequence, [(0, 133)], method, far, LoopConfig(), keyframe_ids=ids)
    assert not lost.accepted and Failing.asked == 1
    off = LoopConfig(guess_from_estimate=False)
    (plain,) = verify_candidates(sequence, [(0, 133)], method, drifted, off, keyframe_ids=ids)
    assert not plain.accepted and "no luck" in plain.reason and Failing.asked == 2


def test_the_loops_stage_verifies_no_more_candidates_than_its_budget(
    loop: SyntheticSequence, sequence: Sequence
) -> None:
    """``detect_loops`` on every 4th frame of the loop as keyframes (ground-truth poses): the candidates left after
    neighbour suppression are all verified without a per-keyframe budget, and only the best-ranked within it."""
    keyframes = np.arange(0, N_FRAMES, 4)
    register = RegisterResult(
        keyframes=keyframes,
        segment=np.zeros(len(keyframes), dtype=np.int64),
        initial_poses=loop.poses[keyframes],
        edges=[],
        descriptors=appearance_descriptors(loop.colors[keyframes]),
        frame_status=np.ones(N_FRAMES, dtype=np.int8),
    )
    method = make_method("identity")
    every = detect_loops(sequence.__getitem__, register, method, LoopConfig(candidates_per_keyframe=0))
    assert every.candidates >= 3
    budget = 2 / len(keyframes)  # two candidates
    few = detect_loops(sequence.__getitem__, register, method, LoopConfig(candidates_per_keyframe=budget))
    assert few.candidates == len(few.edges) == 2
    assert [(e.i, e.j) for e in few.edges] == [(e.i, e.j) for e in every.edges[:2]]
