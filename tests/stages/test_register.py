"""The register stage's refinement: chained odometry / ICP stages, and the fallback to the motion guess.

Frames come from the synthetic room (``recon.synthetic``, 320 x 240, exact poses), so each refined pose is
compared with the true relative pose ``T_a_b = inv(T_world_a) T_world_b``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from recon.config import KeyframeConfig, RefineConfig, RegisterConfig, TrackingConfig, refine_stages
from recon.errors import ConfigError
from recon.geometry import invert_pose, make_pose, rotation_angle_deg, so3_exp
from recon.odometry import pair_depth_max, refine_pose
from recon.pairwise import make_method
from recon.pairwise.base import PairwiseMethodBase
from recon.pairwise.refined import RefinedRegistration
from recon.stages.register import register_sequence
from recon.stages.register.tracking import ModelTracker
from recon.synthetic import SyntheticConfig, SyntheticSequence, render_sequence
from recon.types import Frame, PairResult

GAP = 4  # frames between the two frames of a pair (about 8 cm and 3 deg of motion)
EVERY_5 = KeyframeConfig(policy="every_n", every=5)
"""The keyframe schedule the model-tracking scenarios are written for."""


@pytest.fixture(scope="module")
def room() -> SyntheticSequence:
    return render_sequence(SyntheticConfig(n_frames=GAP + 1, width=320, height=240))


@pytest.fixture(scope="module")
def pair(room: SyntheticSequence) -> tuple[Frame, Frame, np.ndarray]:
    seq = room.to_sequence()
    return seq[0], seq[GAP], invert_pose(room.poses[0]) @ room.poses[GAP]


def pose_error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(metres, degrees) between two poses."""
    d = invert_pose(truth) @ T
    return float(np.linalg.norm(d[:3, 3])), float(rotation_angle_deg(d[:3, :3]))


def perturbed(T: np.ndarray, metres: float, degrees: float) -> np.ndarray:
    """``T`` moved by ``metres`` along a fixed direction and rotated by ``degrees`` about a fixed axis."""
    axis = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    direction = np.array([0.6, 0.0, -0.8])
    return T @ make_pose(so3_exp(np.radians(degrees) * axis), metres * direction)


def test_refine_stages_parse_and_reject_unknown_names() -> None:
    assert refine_stages("hybrid") == ["hybrid"]
    assert refine_stages("point-to-plane+icp") == ["point-to-plane", "icp"]
    with pytest.raises(ConfigError, match="one or more of"):
        refine_stages("hybrid+nope")
    with pytest.raises(ConfigError, match="one or more of"):
        refine_stages("")


@pytest.mark.parametrize("method", ["hybrid", "icp", "colored-icp", "point-to-plane+icp", "hybrid+icp"])
def test_each_refinement_recovers_the_true_pose_from_a_perturbed_start(
    pair: tuple[Frame, Frame, np.ndarray], method: str
) -> None:
    frame_a, frame_b, truth = pair
    start = perturbed(truth, 0.02, 1.5)
    assert pose_error(start, truth)[0] > 0.019
    ref = refine_pose(frame_a, frame_b, start, RefineConfig(method=method))
    assert ref.accepted, ref.reason
    metres, degrees = pose_error(ref.T_a_b, truth)
    # ICP on 2 cm voxels of 160-pixel-wide clouds is biased by a few millimetres on this room.
    assert metres < 0.006 and degrees < 0.3, (method, metres, degrees)
    assert ref.fitness > 0.8


def test_the_depth_limit_rises_only_for_a_scene_mostly_beyond_it(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    """``refine.depth_max`` (3 m) holds while half of each frame's depth lies within it; otherwise the limit is
    the farther frame's median depth, at most ``refine.depth_max_far`` (4 m)."""
    frame_a, _, _ = pair
    config = RefineConfig()

    def flat(depth: float) -> Frame:
        return replace(frame_a, depth=np.full_like(frame_a.depth, depth))

    assert pair_depth_max(flat(2.0), flat(2.0), config) == 3.0
    assert pair_depth_max(flat(2.0), flat(3.5), config) == pytest.approx(3.5)
    assert pair_depth_max(flat(5.0), flat(2.0), config) == 4.0
    assert pair_depth_max(flat(3.5), flat(3.5), replace(config, depth_keep=0.0)) == 3.0


def test_a_scene_beyond_the_depth_limit_is_still_refined(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    """The room at twice its size (depth and motion doubled), without its depth nearer than 3 m: at the fixed
    3 m limit nothing is left to refine with; the raised limit recovers the pose."""
    frame_a, frame_b, truth = pair

    def far(frame: Frame) -> Frame:
        depth = 2.0 * frame.depth
        return replace(frame, depth=np.where(depth > 3.0, depth, 0.0).astype(np.float32))

    far_a, far_b = far(frame_a), far(frame_b)
    far_truth = truth.copy()
    far_truth[:3, 3] *= 2.0
    start = perturbed(far_truth, 0.02, 1.5)
    fixed = refine_pose(far_a, far_b, start, RefineConfig(depth_keep=0.0))
    assert not fixed.accepted and "no valid depth" in fixed.reason
    raised = refine_pose(far_a, far_b, start, RefineConfig())
    assert raised.accepted, raised.reason
    metres, degrees = pose_error(raised.T_a_b, far_truth)
    assert metres < 0.01 and degrees < 0.2, (metres, degrees)


def test_icp_stages_start_from_the_previous_stage(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    """ICP alone from 8 cm off diverges or stalls beyond its correspondence distance; after odometry it
    finishes the job."""
    frame_a, frame_b, truth = pair
    start = np.eye(4)  # about 8 cm and 3 deg from the truth
    alone = refine_pose(frame_a, frame_b, start, RefineConfig(method="icp"), bounds=(1.0, 90.0))
    chained = refine_pose(frame_a, frame_b, start, RefineConfig(method="hybrid+icp"), bounds=(1.0, 90.0))
    assert chained.accepted, chained.reason
    assert pose_error(chained.T_a_b, truth)[0] < 0.006
    assert not alone.accepted or pose_error(alone.T_a_b, truth)[0] > pose_error(chained.T_a_b, truth)[0]


class _Fixed(PairwiseMethodBase):
    """A pairwise method that always answers the same pose (a stand-in for a wrong learned estimate)."""

    name = "fixed"

    def __init__(self, T: np.ndarray, success: bool = True, confidence: float = 0.9) -> None:
        self.T, self.success, self.confidence = T, success, confidence

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        if not self.success:
            return PairResult.failed("no correspondences")
        return PairResult(self.T, True, confidence=self.confidence, information=np.eye(6))


def test_a_wrong_base_pose_falls_back_to_refining_the_motion_guess(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    """The base pose is 15 cm off and refinement moves beyond the 5 cm / 5 deg cap: without ``refine.wide`` that
    is rejected and the unrefined pose fails the depth check; refining the motion guess (the identity here,
    8 cm off) succeeds and is used."""
    frame_a, frame_b, truth = pair
    wrong = perturbed(truth, 0.15, 8.0)
    capped = RegisterConfig(refine=RefineConfig(method="hybrid+icp", wide=False))
    method = RefinedRegistration(_Fixed(wrong), capped)
    without_guess = method.estimate_many([(frame_a, frame_b)])[0]
    assert not without_guess.success
    with_guess = method.estimate_many([(frame_a, frame_b)], [np.eye(4)])[0]
    assert with_guess.success, with_guess.result.reason
    assert with_guess.refined and with_guess.fallback and with_guess.method == "motion guess"
    metres, degrees = pose_error(with_guess.result.T_a_b, truth)
    assert metres < 0.006 and degrees < 0.3
    assert np.linalg.eigvalsh(with_guess.result.information)[0] > 0


def test_a_wide_refinement_stands_on_the_check_after_it(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    """With ``refine.wide`` (the default) the same 15 cm move is taken because the pose after it passes the check;
    a move that ends where the depth disagrees is not, and the unrefined pose is judged instead."""
    frame_a, frame_b, truth = pair
    wide = RegisterConfig(refine=RefineConfig(method="hybrid+icp"))
    estimate = RefinedRegistration(_Fixed(perturbed(truth, 0.15, 8.0)), wide).estimate_many([(frame_a, frame_b)])[0]
    assert estimate.success and estimate.refined and not estimate.fallback and estimate.method == "fixed"
    metres, degrees = pose_error(estimate.result.T_a_b, truth)
    assert metres < 0.006 and degrees < 0.3
    hopeless = RefinedRegistration(_Fixed(perturbed(truth, 1.0, 60.0)), wide).estimate_many([(frame_a, frame_b)])[0]
    assert not hopeless.success and "geometric check" in hopeless.result.reason


class _Named(_Fixed):
    def __init__(self, name: str, T: np.ndarray, success: bool = True, confidence: float = 0.9) -> None:
        super().__init__(T, success, confidence)
        self.name = name


def test_the_fallback_method_comes_before_the_guess_and_names_the_winner(
    pair: tuple[Frame, Frame, np.ndarray],
) -> None:
    frame_a, frame_b, truth = pair
    config = RegisterConfig()
    failing, good = _Named("first", np.eye(4), success=False), _Named("second", perturbed(truth, 0.01, 0.5))
    estimate = RefinedRegistration(failing, config, fallback=good).estimate_many([(frame_a, frame_b)], [np.eye(4)])[0]
    assert estimate.success and estimate.method == "second" and not estimate.fallback
    assert pose_error(estimate.result.T_a_b, truth)[0] < 0.004
    # Both methods failing: the motion guess wins, and the reason of each is kept on the way.
    both = RefinedRegistration(failing, config, fallback=_Named("third", np.eye(4), success=False))
    estimate = both.estimate_many([(frame_a, frame_b)], [np.eye(4)])[0]
    assert estimate.success and estimate.method == "motion guess"
    lost = both.estimate_many([(frame_a, frame_b)])[0]
    assert not lost.success and "third: registration failed" in lost.result.reason
    # The fallback is not asked when the first method's pose is refined and passes.
    kept = RefinedRegistration(good, config, fallback=failing).estimate_many([(frame_a, frame_b)])[0]
    assert kept.method == "second"


def test_an_unrefined_pose_under_the_callers_confidence_gives_way_to_a_fallback_pose_that_reaches_it(
    pair: tuple[Frame, Frame, np.ndarray],
) -> None:
    """Both poses pass the check unrefined (refinement off): by default the base method's stays, as any passing
    pose does; with the loops stage's ``min_confidence`` the fallback's wins where only it reaches the gate, so a
    loop is not dropped for the base method's low confidence while a sure pose of the same pair was at hand."""
    frame_a, frame_b, truth = pair
    unrefined = RegisterConfig(refine=RefineConfig(enabled=False))
    unsure = _Named("first", perturbed(truth, 0.01, 0.5), confidence=0.1)
    sure = _Named("second", perturbed(truth, 0.015, 0.5), confidence=0.7)

    def winner(fallback: _Named, min_confidence: float) -> tuple[str, float]:
        method = RefinedRegistration(unsure, unrefined, fallback=fallback, min_confidence=min_confidence)
        estimate = method.estimate_many([(frame_a, frame_b)])[0]
        assert estimate.success and not estimate.refined, estimate.result.reason
        return estimate.method, estimate.result.confidence

    assert winner(sure, 0.0) == ("first", pytest.approx(0.1))
    assert winner(sure, 0.3) == ("second", pytest.approx(0.7))
    # Under the gate both: no rank between them, the base method's pose stays.
    assert winner(_Named("third", perturbed(truth, 0.015, 0.5), confidence=0.2), 0.3)[0] == "first"


def test_a_good_base_pose_is_kept_and_the_guess_not_used(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    frame_a, frame_b, truth = pair
    method = RefinedRegistration(_Fixed(perturbed(truth, 0.01, 0.5)), RegisterConfig())
    estimate = method.estimate_many([(frame_a, frame_b)], [perturbed(truth, 0.2, 10.0)])[0]
    assert estimate.success and estimate.refined and not estimate.fallback
    assert pose_error(estimate.result.T_a_b, truth)[0] < 0.004


def test_a_failed_base_method_uses_the_guess_and_reports_both_reasons(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    frame_a, frame_b, truth = pair
    method = RefinedRegistration(_Fixed(np.eye(4), success=False), RegisterConfig())
    estimate = method.estimate_many([(frame_a, frame_b)], [np.eye(4)])[0]
    assert estimate.success and estimate.fallback
    assert pose_error(estimate.result.T_a_b, truth)[0] < 0.004
    # A guess far outside the bounds of refine.guess_max_translation cannot rescue it.
    tight = RegisterConfig(refine=RefineConfig(guess_max_translation=0.01))
    failed = RefinedRegistration(_Fixed(np.eye(4), success=False), tight).estimate_many(
        [(frame_a, frame_b)], [np.eye(4)]
    )[0]
    assert not failed.success
    assert "no correspondences" in failed.result.reason and "motion guess" in failed.result.reason


@pytest.mark.parametrize(("method", "colored"), [("point-to-plane", False), ("hybrid", True)])
def test_the_model_tracks_a_near_guess_and_rejects_a_far_one(
    pair: tuple[Frame, Frame, np.ndarray], method: str, colored: bool
) -> None:
    """Frame-to-model tracking: a pose 2 cm off is pulled to within 1 cm of the truth (odometry at 320 pixels
    against a model of one frame 8 cm away) and the frame joins the model; a guess 30 cm off moves beyond the
    odometry's bounds, so the frame is neither tracked nor fused. The model keeps colour only for a method that
    reads it."""
    frame_a, frame_b, truth = pair
    config = RegisterConfig()
    config.tracking.method, config.tracking.width = method, 320
    tracker = ModelTracker(config)
    tracker.restart(frame_a)
    assert tracker.volume is not None and tracker.volume.frames_integrated == 1
    assert tracker.volume.color is colored
    assert tracker.track(frame_b, perturbed(truth, 0.3, 10.0)) is None
    assert tracker.volume.frames_integrated == 1
    tracked = tracker.track(frame_b, perturbed(truth, 0.02, 1.0))
    assert tracked is not None
    metres, degrees = pose_error(tracked, truth)
    assert metres < 0.01 and degrees < 0.3
    assert tracker.volume.frames_integrated == 2


def _occluded(frame: Frame, rows: slice, cols: slice) -> Frame:
    """``frame`` with a grey board 0.6 m from the camera over ``rows`` x ``cols`` (someone walking by)."""
    color, depth = frame.color.copy(), frame.depth.copy()
    color[rows, cols], depth[rows, cols] = 128, 0.6
    return replace(frame, color=color, depth=depth)


def test_the_model_tracks_past_someone_in_front_of_it_and_leaves_them_out_of_the_model(
    pair: tuple[Frame, Frame, np.ndarray],
) -> None:
    """A board 0.6 m from the camera over a fifth of the image (the room 1-4 m away): tracked
    within 2 cm and 0.3 deg (a model of one frame, that much of the frame's constraints gone), and the model seen from
    there afterwards still holds the room behind the board, not the board;
    over most of the frame it is a bad guess rather than a passer-by, and tracking refuses the frame as before."""
    frame_a, frame_b, truth = pair
    config = RegisterConfig()
    config.tracking.width = 320
    tracker = ModelTracker(config)
    tracker.restart(frame_a)
    rows, cols = slice(60, 180), slice(60, 188)
    occluded = _occluded(frame_b, rows, cols)
    tracked = tracker.track(occluded, perturbed(truth, 0.02, 1.0))
    assert tracked is not None
    metres, degrees = pose_error(tracked, truth)
    assert metres < 0.02 and degrees < 0.3
    assert tracker.volume is not None
    _, model_depth = tracker.volume.ray_cast(truth, frame_b.intrinsics, occluded.depth, 1.0)
    behind, room = model_depth[rows, cols], frame_b.depth[rows, cols]
    seen = (behind > 0) & (room > 0)
    assert seen.mean() > 0.5  # the room frame a saw behind it
    # The board is left out where the model held the room behind it (where it held nothing yet, as where frame a saw
    # nothing, a board is a new surface like any other): fused whole, it would cover nine tenths of its pixels.
    assert np.mean(np.abs(behind - 0.6) < 0.1) < 0.4
    crowded = ModelTracker(config)
    crowded.restart(frame_a)
    assert crowded.track(_occluded(frame_b, slice(0, 240), slice(0, 200)), perturbed(truth, 0.02, 1.0)) is None


def test_the_tracking_odometry_runs_its_own_iterations(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    """``tracking.iterations`` reaches the odometry against the model: the near guess that the default iterations
    track is refused after a single Gauss-Newton step (not converged), and nothing is fused."""
    frame_a, frame_b, truth = pair
    for iterations, tracked in (([1], False), (TrackingConfig().iterations, True)):
        tracker = ModelTracker(RegisterConfig(tracking=TrackingConfig(iterations=iterations)))
        tracker.restart(frame_a)
        assert (tracker.track(frame_b, perturbed(truth, 0.02, 1.0)) is not None) is tracked
        assert tracker.volume is not None and tracker.volume.frames_integrated == 1 + tracked


def test_a_mature_model_fuses_every_fuse_every_th_tracked_frame(noisy_room: SyntheticSequence) -> None:
    """Once mature, the model fuses every ``tracking.fuse_every``-th frame it accepts (while young, every one). The
    box room's walls leave point-to-plane tracking from a guess 1 cm off within a few cm and refuse a frame now and
    then, so the count is of the frames accepted."""
    seq = noisy_room.to_sequence()

    def accepted(tracker: ModelTracker) -> int:
        tracker.restart(seq[0])
        count = 0
        for i in range(1, 9):
            truth = invert_pose(noisy_room.poses[0]) @ noisy_room.poses[i]
            tracked = tracker.track(seq[i], perturbed(truth, 0.01, 0.5))
            if tracked is not None:
                assert pose_error(tracked, truth)[0] < 0.05
                count += 1
        assert count >= 5
        return count

    for fuse_every in (1, 2, 3):
        tracker = ModelTracker(RegisterConfig(tracking=TrackingConfig(min_frames=1, fuse_every=fuse_every)))
        tracked = accepted(tracker)
        assert tracker.volume is not None and tracker.volume.frames_integrated == 1 + tracked // fuse_every
    young = ModelTracker(RegisterConfig(tracking=TrackingConfig(fuse_every=2)))  # min_frames 10: fuses all it tracks
    tracked = accepted(young)
    assert young.volume is not None and young.volume.frames_integrated == 1 + tracked


class _Truth(PairwiseMethodBase):
    """A pairwise method that answers the true relative pose of the frames' ground truth."""

    name = "truth"

    def __init__(self) -> None:
        self.calls = 0

    def _register(self, frame_a: Frame, frame_b: Frame) -> PairResult:
        assert frame_a.T_world_cam is not None and frame_b.T_world_cam is not None
        self.calls += 1
        T = invert_pose(frame_a.T_world_cam) @ frame_b.T_world_cam
        return PairResult(T, True, confidence=0.9, information=np.eye(6))


@pytest.fixture(scope="module")
def noisy_room() -> SyntheticSequence:
    """31 frames at 320 x 240 with Kinect-like depth noise (4 mm at 1 m, growing with depth squared)."""
    return render_sequence(SyntheticConfig(n_frames=31, width=320, height=240, depth_noise_std=0.004))


def test_model_tracking_refines_every_keyframe_edge_and_tracks_the_frames_between(
    noisy_room: SyntheticSequence,
) -> None:
    """Each consecutive keyframe edge comes from the model and every frame between keyframes is tracked against
    it, within 2.5 cm of the truth (the first edges, against a model of a few frames, are the worst)."""
    seq = noisy_room.to_sequence()
    config = RegisterConfig(tracking=TrackingConfig(min_sequence_frames=0, min_frames=1))
    result = register_sequence(seq.__getitem__, seq.timestamps, _Truth(), config)
    odometry = [e for e in result.edges if e.kind == "odometry"]
    assert len(odometry) == len(result.keyframes) - 1 == result.counts["model_tracked"]
    assert set(result.tracked_frames.tolist()) == set(range(31)) - set(result.keyframes.tolist())
    poses = noisy_room.poses
    for f, anchor, T in zip(result.tracked_frames, result.tracked_anchor, result.tracked_relative, strict=True):
        metres, degrees = pose_error(T, invert_pose(poses[anchor]) @ poses[f])
        assert metres < 0.025 and degrees < 0.5, (f, metres, degrees)
    # By default a sequence this short (31 < tracking.min_sequence_frames) is registered frame to frame.
    untracked = register_sequence(seq.__getitem__, seq.timestamps, _Truth(), RegisterConfig())
    assert untracked.counts["model_tracked"] == 0 and len(untracked.tracked_frames) == 0
    assert untracked.counts["skip"] > 0 == result.counts["skip"]  # model-tracked edges replace the skip edges


def test_while_the_model_holds_keyframe_pairs_start_from_the_motion_guess(noisy_room: SyntheticSequence) -> None:
    """Once a keyframe edge came from the model, the next pair is the constant-velocity guess refined: the base
    method is asked only for the pairs before that (the first two), and the edges still come from the model."""
    seq = noisy_room.to_sequence()
    config = RegisterConfig(tracking=TrackingConfig(min_sequence_frames=0, min_frames=1), keyframes=EVERY_5)
    base = _Truth()
    result = register_sequence(seq.__getitem__, seq.timestamps, base, config)
    odometry = [e for e in result.edges if e.kind == "odometry"]
    assert len(odometry) == len(result.keyframes) - 1 == result.counts["model_tracked"] == 6
    assert base.calls == 1  # keyframe 5; from keyframe 10 on the model held
    assert [e.method for e in odometry] == ["truth"] + ["motion guess"] * 5
    poses = noisy_room.poses
    # The first edge is usually 1.1-1.4 cm off; once, in a fresh clone beside a benchmark, 2.505 cm (Open3D's ray cast
    # of a young model re-estimates its ray ranges, "Could not generate full range map", and can miss pixels).
    for e in odometry:
        metres, degrees = pose_error(e.T_i_j, invert_pose(poses[e.i]) @ poses[e.j])
        assert metres < 0.03 and degrees < 0.5, (e.i, e.j, metres, degrees)


def test_a_motion_guess_is_refined_and_checked_or_refused(pair: tuple[Frame, Frame, np.ndarray]) -> None:
    """``estimate_from_guess``: a guess 2 cm off is refined to the truth; one 60 cm off is refused (None), so the
    caller registers the pair with the base method instead."""
    frame_a, frame_b, truth = pair
    refined = RefinedRegistration(_Truth(), RegisterConfig())
    near = refined.estimate_from_guess(frame_a, frame_b, perturbed(truth, 0.02, 1.0))
    assert near is not None and near.success and near.refined and near.method == "motion guess"
    metres, degrees = pose_error(near.result.T_a_b, truth)
    assert metres < 0.005 and degrees < 0.2
    assert refined.estimate_from_guess(frame_a, frame_b, perturbed(truth, 0.6, 1.0)) is None


def test_tracking_every_second_frame_still_gives_model_edges(noisy_room: SyntheticSequence) -> None:
    """``tracking.every=2``: of the frames between keyframes only those an even number of frames after their
    keyframe are tracked (and fused); every consecutive keyframe edge still comes from the model, near the truth."""
    seq = noisy_room.to_sequence()
    config = RegisterConfig(tracking=TrackingConfig(min_sequence_frames=0, min_frames=1, every=2), keyframes=EVERY_5)
    result = register_sequence(seq.__getitem__, seq.timestamps, _Truth(), config)
    odometry = [e for e in result.edges if e.kind == "odometry"]
    assert len(odometry) == len(result.keyframes) - 1 == result.counts["model_tracked"]
    assert set(result.tracked_frames.tolist()) == {f for f in range(31) if f % 5 in (2, 4)}
    poses = noisy_room.poses
    for e in odometry:
        metres, degrees = pose_error(e.T_i_j, invert_pose(poses[e.i]) @ poses[e.j])
        assert metres < 0.025 and degrees < 0.5, (e.i, e.j, metres, degrees)


def test_a_young_model_tracks_but_its_poses_are_not_used(noisy_room: SyntheticSequence) -> None:
    """Until the model holds ``tracking.min_frames`` frames, edges stay frame to frame and the frames between are
    left to interpolation; from then on the model's poses are used."""
    seq = noisy_room.to_sequence()
    config = RegisterConfig(tracking=TrackingConfig(min_sequence_frames=0, min_frames=10), keyframes=EVERY_5)
    result = register_sequence(seq.__getitem__, seq.timestamps, make_method("identity"), config)
    # The model holds keyframe 0 and frames 1-4 when keyframe 5 is tracked, frames 0-9 at keyframe 10.
    assert result.counts["model_tracked"] == len([k for k in result.keyframes if k >= 10])
    assert set(result.tracked_frames.tolist()) == {f for f in range(10, 31)} - set(result.keyframes.tolist())


def test_odometry_for_the_frames_between_keeps_the_models_poses(noisy_room: SyntheticSequence) -> None:
    """``intermediate=odometry`` tracks only the frames the model left: those before the model is used get
    frame-to-keyframe odometry, the model-tracked ones keep the model's pose."""
    seq = noisy_room.to_sequence()
    config = RegisterConfig(tracking=TrackingConfig(min_sequence_frames=0, min_frames=10), keyframes=EVERY_5)
    model_only = register_sequence(seq.__getitem__, seq.timestamps, make_method("identity"), config)
    both = register_sequence(
        seq.__getitem__, seq.timestamps, make_method("identity"), replace(config, intermediate="odometry")
    )
    between = set(range(31)) - set(both.keyframes.tolist())
    assert set(both.tracked_frames.tolist()) == between
    # Frames 1-4 and 6-9, before the model holds 10 frames; the model's runs are not bit-reproducible
    # (Open3D's ray cast and odometry differ by ~0.5 mm between runs), so the split is counted.
    assert both.counts["odometry_tracked"] == len(between) - len(model_only.tracked_frames) == 8


def test_slow_video_keeps_every_fifth_frame_and_far_apart_frames_are_registered_frame_to_frame() -> None:
    config = RegisterConfig()
    config.refine.enabled = False  # the truth needs no refinement
    slow = render_sequence(SyntheticConfig(n_frames=31, width=160, height=120)).to_sequence()  # 2 cm, 1 deg a frame
    result = register_sequence(slow.__getitem__, slow.timestamps, _Truth(), config)
    gaps = np.diff(result.keyframes)
    assert set(gaps[:-1].tolist()) == {5}  # odometry of frames 0 and 1 measured the motion before any keyframe pair
    fast = render_sequence(SyntheticConfig(n_frames=12, width=160, height=120, pan_deg_per_frame=8.0)).to_sequence()
    result = register_sequence(fast.__getitem__, fast.timestamps, _Truth(), config)
    assert result.keyframes.tolist() == list(range(12)) and result.counts["bridge"] == 0


def test_a_keyframe_pair_beyond_the_motion_limits_is_replaced_by_a_closer_frame() -> None:
    """Video that speeds up eightfold after frame 10 (2 cm, 1 deg a frame, then 16 cm, 8 deg): the keyframe
    scheduled 5 frames after frame 10 would be 80 cm away; it is refused and the frames after 10 are registered
    frame to frame, so no pair more than one frame apart moves beyond 1.5x the 10 cm / 10 deg limits."""
    config = RegisterConfig()
    config.refine.enabled = False  # the truth needs no refinement
    room = render_sequence(SyntheticConfig(n_frames=75, width=160, height=120)).to_sequence()
    speeding_up = room.select([*range(10), *range(10, 75, 8)])
    result = register_sequence(speeding_up.__getitem__, speeding_up.timestamps, _Truth(), config)
    poses = speeding_up.ground_truth.poses
    for i, j in zip(result.keyframes[:-1], result.keyframes[1:], strict=True):
        motion = invert_pose(poses[i]) @ poses[j]
        far = np.linalg.norm(motion[:3, 3]) > 0.15 or rotation_angle_deg(motion[:3, :3]) > 15.0
        assert j - i == 1 or not far, (i, j)
    assert result.counts["keyframes_refused"] >= 1 and result.counts["bridge"] == 0
    assert result.keyframes[:3].tolist() == [0, 5, 10]  # the slow part keeps every 5th frame
