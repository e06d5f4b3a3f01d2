"""Configuration: dataclasses with defaults in code, partial YAML overrides, ``--set`` dotlist overrides.

OmegaConf's structured configs do the merging and the checks: an unknown key or a value of the
wrong type is a ``ConfigError`` naming the key.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from recon.errors import ConfigError

logger = logging.getLogger(__name__)

__all__ = [
    "MISSING",
    "Config",
    "ExportConfig",
    "InputConfig",
    "ModelConfig",
    "RegisterConfig",
    "RunConfig",
    "TrainConfig",
    "config_dict",
    "load_config",
    "to_yaml",
]


@dataclass
class InputConfig:
    """How a sequence is read. Empty values mean: take what the recording says."""

    intrinsics: str = ""
    """``fx,fy,cx,cy`` or a sensor preset name; required where the recording carries none."""
    depth_scale: float = 0.0
    """Raw depth units per metre (1000 for mm, 5000 for TUM); 0 = the format's own default."""
    depth_max: float = 0.0
    """Depth beyond this many metres is treated as invalid; 0 = keep all."""
    start: int = 0
    stop: int = -1
    """First frame and one past the last frame to use; -1 = to the end."""
    step: int = 1
    color_registration: str = "auto"
    """Colour-to-depth registration (``recon.colorreg``). ``auto``: fitted on ``color_registration_frames``
    frames and applied when it lines colour edges up with depth edges clearly better than the recording as
    stored (7-Scenes, whose Kinect v1 colour was never registered: yes; SUN3D, TUM, synthetic: no); ``off``;
    or ``scale,shift_x,shift_y,baseline_x`` (pixels, metres) to apply those numbers. Measured on RedKitchen
    (1000 frames, train.steps=0): ATE 4.40 -> 4.10 cm, trajectory scale 1.039 -> 1.002 (Sim(3) fit)."""
    color_registration_frames: int = 8
    """``auto``: frames, spread evenly over the sequence, the registration is fitted on."""
    color_topic: str = ""
    """MCAP: the colour image topic; empty = the one colour image topic the recording has."""
    depth_topic: str = ""
    """MCAP: the depth image topic; empty = the one depth image topic the recording has."""
    camera_info_topic: str = ""
    """MCAP: the camera info / calibration topic; empty = the one beside the colour topic."""


@dataclass
class ModelConfig:
    """The paper's registration model: architecture, matching, alignment, rendering and loss weights.

    Options ending in ``_train`` / ``_test`` apply during training / inference separately, as the paper
    ablates them (Sec. 5.3). Architecture fields are stored in every checkpoint; a checkpoint only loads
    into a model with the same architecture.
    """

    image_height: int = 96
    image_width: int = 128
    """Input size the frames are resized to (the paper: 128 x 128). Must be divisible by ``coarse_factor``."""
    feature_dim: int = 32
    """F, features per pixel (the paper: 32)."""
    encoder_width: int = 32
    """Channels inside the encoder (the paper's ResNet-18 layer1: 64; 32 is 2x cheaper on CPU)."""
    encoder_shared_blocks: bool = True
    """Reuse the first residual stage as the second (the original code's ``layer2 = resnet.layer1``)."""
    precision: str = "auto"
    """The encoder's and the matching shortlist's precision: ``auto`` (bfloat16 where the CPU computes it natively,
    float32 elsewhere: emulated bf16 is 7-68x slower), ``float32`` or ``bfloat16`` (``recon.model.precision``)."""
    num_correspondences: int = 400
    """k, correspondences kept, half from each direction."""
    ratio_test_train: bool = True
    ratio_test_test: bool = True
    """Weigh by Lowe's ratio (w = 1 - D1 / D2); off: w = 1 - D1 (feature distance only, the ablation)."""
    matching_train: str = "coarse_to_fine"
    matching_test: str = "coarse_to_fine"
    """``full`` (exact, every point against every point), ``coarse_to_fine`` (approximate: shortlist
    on a pooled grid, then exact among the shortlisted full-resolution pixels) or ``random_grid`` (exact on a
    random stride-2 subset of pixels, the feasibility run's training shortcut)."""
    coarse_factor: int = 4
    """Pooling factor of the coarse grid for ``coarse_to_fine``."""
    coarse_candidates: int = 16
    """Coarse cells shortlisted per source cell for ``coarse_to_fine``."""
    randomized_train: bool = True
    randomized_test: bool = True
    """Randomized optimisation (t subsets, lowest weighted residual wins); off: one fit on all k."""
    subsets_train: int = 10
    subsets_test: int = 100
    subset_size_train: int = 80
    subset_size_test: int = 80
    """Correspondences per subset. The paper trains with 10 x 80 and tests with 100 x 20; at test 20 and 80
    gave the same held-out accuracy here with the inlier refit (SUN3D fragment-2 and 7-Scenes 800-999)."""
    refit_threshold_train: float = 0.0
    refit_threshold_test: float = 0.1
    """After the randomized optimisation, refit on the correspondences within this many metres of the chosen
    pose, then within half and a quarter of it; 0 = off, the paper (``recon.model.procrustes.refit_inliers``).
    Measured on held-out pairs (shipped weights): t@5cm SUN3D fragment-2 86.7 -> 100, 7-Scenes 83.3 -> 96.7."""
    subset_selection: str = "distance"
    """How the best subset fit is chosen: ``squared`` (the paper's Eq. 4: weighted squared residual over
    all k) or ``distance`` (weighted mean distance; robust to gross outliers, see procrustes.py)."""
    render_mode: str = "other"
    """``other``: render each view from the other view's cloud (the paper); ``joint``: both clouds (ablation)."""
    render_radius: float = 2.0
    """Splat radius in pixels."""
    render_depth_tau: float = 0.05
    """Soft z-buffer temperature in metres: a point this far behind the nearest one weighs e^-1 as much."""
    loss_rgb: float = 1.0
    loss_depth: float = 1.0
    loss_corr: float = 0.1
    min_valid_points: int = 400
    """Inference: a frame with fewer valid-depth pixels at the model's resolution fails the pair."""
    min_correspondences: int = 20
    """Inference: fewer correspondences with a positive weight than this fails the pair."""
    inlier_threshold: float = 0.05
    """Inference: residual (metres) under which a correspondence counts for the confidence."""
    seed: int = 0
    """Seed of the random subsets at inference (so a pair always gets the same answer)."""


@dataclass
class TrainConfig:
    """Unsupervised training (Sec. 4 of the paper): pairs a fixed frame gap apart, Adam, no pose labels."""

    steps: int = 100
    """The default is the budget of ``recon run``'s train stage (fine-tuning the shipped model on the sequence
    itself); ``configs/cpu.yaml`` (3,500) and ``configs/paper.yaml`` (200,000, the paper's) train from scratch."""
    adopt_min_gain: float = 0.02
    """``recon run``: the adapted weights replace the starting ones for registration only when they lower the
    mean test-time loss of the evaluation pairs (``total``, no ground truth) by at least this fraction; else the
    report says why they were not adopted. Measured (100 steps): the loss fell 0.2-1.0% on the benchmark's
    real sequences, and the adapted weights never lowered ATE; on SUN3D fragment-1 they raised it from 2.5 to
    4.7 cm (a wrong first pose that slides along the room's planes)."""
    batch_size: int = 2
    """Pairs per step (the paper: 8, in ``configs/paper.yaml``)."""
    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.99
    frame_gap: int = 20
    gap_jitter: int = 0
    """Draw each pair's gap uniformly from [frame_gap - gap_jitter, frame_gap + gap_jitter]."""
    seed: int = 0
    device: str = "auto"
    """``auto`` (CUDA when present), ``cpu`` or ``cuda[:N]``."""
    num_threads: int = 1
    """CPU threads for torch (one beat two on a busy 2-core machine, 6x); 0 = torch's default."""
    grad_clip: float = 10.0
    """Clip the gradient norm (0 = off); a near-degenerate SVD occasionally gives huge gradients."""
    checkpoint_every: int = 250
    log_every: int = 10
    val_every: int = 250
    val_pairs: int = 16
    """Validation pairs (from sequences with ground truth; monitoring only, never in the loss)."""
    cache_frames: int = 4000
    """Resized frames kept in memory (about 90 KB each at 96 x 128)."""


@dataclass
class PoseGraphConfig:
    """Pose-graph optimisation (``recon.posegraph``): GTSAM Pose3 graph, robust to wrong loop closures."""

    robust: str = "gnc"
    """How loop edges are treated: ``gnc`` (graduated non-convexity, truncated least squares, trusted edges
    as known inliers), ``cauchy`` (Cauchy kernel on loop edges, plain Levenberg-Marquardt) or ``none``
    (every edge Gaussian)."""
    include_loops: bool = True
    """False: leave loop edges out (odometry and bridge edges only)."""
    inlier_probability: float = 0.99
    """Inlier threshold as a chi-square probability (6 degrees of freedom): a loop whose squared whitened
    residual exceeds the quantile (16.8 at 0.99) is an outlier; GNC's truncation level, and the test that
    classifies loops after a Cauchy solve. Higher keeps more loops."""
    inlier_weight: float = 0.5
    """``robust=gnc``: a loop edge is kept when its final GNC weight exceeds this."""
    cauchy_scale: float = 3.0
    """Cauchy kernel scale in whitened residual units (``robust=cauchy``)."""
    prior_sigma: float = 1e-6
    """Sigma (radians and metres) of the prior holding node 0 at its initial pose."""
    max_iterations: int = 100
    """Levenberg-Marquardt iterations per solve."""
    gnc_max_iterations: int = 100
    """GNC outer iterations (each one a Levenberg-Marquardt solve)."""
    relative_error_tol: float = 1e-5
    """Levenberg-Marquardt stops when the error decreases by less than this fraction."""
    disconnected: str = "error"
    """Nodes not linked to node 0 by odometry or bridge edges: ``error`` (ValueError) or ``anchor`` (keep each
    such component at its initial poses with a prior on its first node)."""


@dataclass
class FuseConfig:
    """TSDF fusion (``recon.fuse``): Open3D ``VoxelBlockGrid`` integration and mesh extraction."""

    voxel_size: float = 0.01
    """Voxel edge in metres (640 x 480 on 2 busy cores: about 30 ms per frame at 1 cm, 11 ms at 2 cm)."""
    block_resolution: int = 8
    """Voxels per block edge (8 or 16; 8 integrated twice as fast here, with the same mesh)."""
    block_count: int = 20000
    """Blocks allocated up front: ``block_resolution^3`` voxels of 20 bytes each (10 KB per block at 8, so
    about 200 MB). The CPU hash map doubles when full, which costs a pause; a room at 1 cm fills 10-40 K."""
    trunc_voxel_multiplier: float = 8.0
    """Truncation band in voxels (8 x 1 cm = 8 cm). Wider bands smear surfaces near depth edges: with 2 cm
    voxels a 16 cm band tripled the mean surface error of an 8 cm one (3.7 vs 1.2 mm)."""
    depth_min: float = 0.1
    depth_max: float = 3.0
    """Depth outside [depth_min, depth_max] metres is ignored."""
    every_kth: int = 1
    """Integrate every k-th frame only."""
    weight_threshold: float = 3.0
    """Mesh only voxels observed at least this many times (fewer frames than this give an empty mesh)."""
    min_fragment_triangles: int = 100
    """Drop connected mesh pieces with fewer triangles than this (0 = keep all)."""
    min_fragment_fraction: float = 0.0
    """Also drop pieces smaller than this fraction of the largest piece's triangles (0 = off)."""
    device: str = "CPU:0"
    """Open3D device (``CPU:0`` or ``CUDA:0``)."""


@dataclass
class LoopConfig:
    """Loop closures (``recon.loops``): candidates by appearance and by proximity in the current pose
    estimate, each verified by pairwise registration and a depth-overlap check."""

    enabled: bool = True
    method: str = "learned"
    """Pairwise method (a ``recon.pairwise`` name) that registers each candidate, e.g. ``sift-refit``."""
    min_frame_gap: int = 30
    """Candidates join keyframes at least this far apart in ``keyframe_ids`` (frame indices), so that
    neighbours along the trajectory, which odometry already links, are not taken for loops."""
    appearance_top_k: int = 3
    """Appearance candidates per keyframe: its k most similar keyframes beyond the gap (0 = off)."""
    appearance_min_similarity: float = 0.85
    """Cosine similarity of the global descriptors below which no appearance candidate is made. Calibrated
    for ``recon.loops.appearance_descriptor``; other descriptors (pooled learned features) need their own."""
    proximity_radius: float = 0.5
    """Proximity candidates: camera centres within this many metres in the current estimate (0 = off)."""
    proximity_max_angle_deg: float = 30.0
    """... and optical axes within this many degrees of each other."""
    proximity_rank: str = "drift"
    """Order of the proximity candidates before the cap: ``distance`` (nearest first) or ``drift`` (distance over
    the square root of the frames between the two: drift grows like a random walk, so a revisit after a long
    excursion constrains more than a near pair a few seconds apart). RedKitchen, 1000 frames, 200 candidates:
    ATE 4.10 cm by distance (its 200 never reached the return to the start, frames 0-99 vs 900-999), 3.71 by
    drift; with 400 candidates by drift 4.30 (more verified loops, whose relative poses are 2.3 cm off median
    against 0.7 cm for consecutive keyframes)."""
    max_candidates: int = 200
    """At most this many candidates in all, taken alternately from the best appearance and proximity ones."""
    min_confidence: float = 0.3
    """Verification: the registration's confidence (inlier ratio) must reach this."""
    min_overlap: float = 0.3
    """Verification: fraction of frame j's valid depth pixels that, moved into frame i by the registered
    pose, land inside frame i's image with depth agreeing with frame i's depth."""
    max_residual: float = 0.05
    """Verification: median |depth difference| in metres over the pixels of j that land on valid depth in i."""
    depth_tolerance: float = 0.04
    """Depth agreement for the overlap: |difference| <= max(this many metres, ``depth_tolerance_rel`` * depth)."""
    depth_tolerance_rel: float = 0.03
    overlap_stride: int = 2
    """Use every n-th pixel (in both directions) of frame j for the overlap check."""
    max_estimate_translation: float = 0.0
    """Reject a loop whose pose differs from the current estimate's relative pose by more than this many
    metres (0 = off: drift is what loops correct, so this only suits a trusted estimate)."""
    max_estimate_rotation_deg: float = 0.0
    """The same for rotation, degrees (0 = off)."""
    batch_size: int = 8
    """Candidates registered per ``register_many`` call (methods that batch, e.g. ``learned`` on a GPU)."""
    guess_from_estimate: bool = True
    """Where the pairwise method's pose of a candidate fails, refine the relative pose of the current
    (chained) estimate instead (``recon.register.RefinedRegistration``; within ``register.refine_guess_max_*``),
    then verify it like any other. Measured on RedKitchen (1000 frames, train.steps=0): 126 of 200 candidates
    kept instead of 114, ATE 4.55 -> 4.43 cm (Sim3 3.86 -> 3.71)."""


@dataclass
class RegisterConfig:
    """The register stage (``recon.register.register_sequence``): keyframes, pairwise edges between them,
    geometric refinement, bridging of failed pairs, and the poses of the frames between keyframes."""

    method: str = "learned"
    """Pairwise method (a ``recon.pairwise`` name) for keyframe edges and loop closures, e.g. ``sift-refit``."""
    checkpoint: str = ""
    """``learned`` only: a ``model.pt`` path; empty = the train stage's adapted model, or the shipped weights
    when ``train.steps=0``; ``random-init`` = the untrained network (seed ``model.seed``)."""
    keyframe_policy: str = "every_n"
    """``every_n``: every ``keyframe_every``-th frame; ``motion``: a new keyframe when the motion tracked by
    RGB-D odometry since the last one exceeds ``keyframe_translation`` / ``keyframe_rotation_deg`` or its
    depth overlap drops below ``keyframe_min_overlap``."""
    keyframe_every: int = 5
    """``every_n``: frames between keyframes. Measured (learned + hybrid refinement, ATE): RedKitchen 1000 frames
    4.6 cm at 5 with skip edges, 4.8 cm at 3 without; SUN3D fragment-2 1.35 vs 2.2 cm; but RedKitchen frames
    0-299 3.5 vs 2.0 cm. About 6 fps end to end either way on the 2 shared cores. With four odometry levels,
    skip edges and loops refined from the estimate: RedKitchen 4.46 / 3.51 cm (SE3 / Sim3) at 3 vs 4.43 / 3.71 at
    5, for two thirds more register time."""
    keyframe_translation: float = 0.08
    """``motion``: metres of camera motion since the last keyframe that start a new one."""
    keyframe_rotation_deg: float = 8.0
    """``motion``: degrees of rotation since the last keyframe that start a new one."""
    keyframe_min_overlap: float = 0.6
    """``motion``: a frame whose depth overlap with the last keyframe falls below this starts a new one."""
    keyframe_max_gap: int = 30
    """``motion``: at most this many frames between keyframes."""
    min_depth_pixels: int = 1000
    """A frame with fewer valid depth pixels (at its own resolution) is never a keyframe; a scheduled keyframe
    moves to the next frame that has enough."""
    skip_edges: bool = True
    """Also register keyframes k and k + 2 (judged by the robust solver like loops; rescue a blurred keyframe).
    They double the pairwise registrations; see ``keyframe_every`` for what they changed."""
    refine: bool = True
    """Refine each pairwise pose with Open3D tensor RGB-D odometry initialised from it."""
    refine_method: str = "hybrid"
    """Refinement stages joined by ``+``, run in order, each from the previous pose: RGB-D odometry
    ``point-to-plane`` or ``hybrid`` (depth + intensity), multi-scale ICP ``icp`` (point-to-plane) or
    ``colored-icp``; e.g. ``point-to-plane+colored-icp``. Measured ATE (SE3 / Sim3 cm, learned, train.steps=0,
    four odometry levels): RedKitchen 1000 frames hybrid 4.55 / 3.86, hybrid+icp 6.18 / 6.13,
    point-to-plane (three levels) 6.97 / 6.85; SUN3D fragment-2 hybrid 1.14 / 0.69, point-to-plane 0.85 / 0.54,
    point-to-plane+icp 0.84 / 0.53; fragment-1 hybrid 2.69 / 1.55, point-to-plane 4.89 / 3.65, hybrid+icp 3.71 /
    2.20. Geometry-only stages shrink the trajectory less but bend it more on RedKitchen, and slide on
    fragment-1's planes; hybrid is the one that holds everywhere."""
    refine_width: int = 320
    """Image width for refinement (320: half of 640 x 480, 2-4x faster than full size and as accurate here);
    narrower images are used as they are. Depth is subsampled, colour area-averaged."""
    refine_iterations: list[int] = field(default_factory=lambda: [10, 10, 10, 5])
    """RGB-D odometry stages: Gauss-Newton iterations per pyramid level, coarsest first (one entry per level).
    Measured: the three levels [10, 10, 5] did not converge from a start 8 cm off (synthetic room, 33 mm
    left; four levels: 0.4 mm, 137 vs 118 ms); ATE (learned, train.steps=0) SUN3D fragment-1 4.76 -> 2.69 cm,
    fragment-2 1.35 -> 1.14 cm."""
    refine_depth_max: float = 3.0
    """Depth beyond this many metres is ignored by the refinement (Open3D's reconstruction system uses 3 m too:
    a structured-light sensor's depth error grows with the square of the range). Measured ATE (SE3 cm, learned,
    train.steps=0) at 4 / 3.5 / 3 / 2.75 / 2.5 m: SUN3D fragment-2 1.13 / 0.96 / 0.73 / 0.85 / 1.00, fragment-1
    2.45 / 1.78 / 2.20 / 2.28 / 2.29; RedKitchen 4.10 (4 m) vs 4.13 (3 m). Pairs 5 frames apart on fragment-2,
    from the true pose: hybrid odometry's translation is 3.4% short at 4 m and unbiased (median) at 3 m."""
    refine_depth_keep: float = 0.5
    """``refine_depth_max`` holds unless less than this fraction of a frame's valid depth lies within it: then the
    odometry's limit for that pair rises to this quantile of the frame's depth (0: never), at most to
    ``refine_depth_max_far``. A scene mostly beyond the limit leaves too few constraints and the pose slides:
    SUN3D fragment-1 (median depth 3.4 m, 64% of it beyond 3 m) ATE SE3 / Sim3 2.20 / 1.56 -> 2.08 / 1.24 cm at
    0.5 (refine_width 288 / 352 / 384: 2.40 / 2.26 / 2.24 -> 2.08 / 2.12 / 2.09 SE3; keep 0.4 / 0.6 / 0.7: 2.16
    / 2.34 / 1.98); every other benchmark set (median depth under 3 m) is unchanged. Frame-to-model tracking
    keeps ``refine_depth_max``: its model is fused to that depth."""
    refine_depth_max_far: float = 4.0
    """The farthest the odometry's depth limit rises to (``refine_depth_keep``), metres."""
    refine_depth_outlier: float = 0.07
    """Odometry: a pixel pair whose depths differ by more than this many metres is no correspondence (Open3D's
    default) ..."""
    refine_depth_huber: float = 0.05
    """... and the depth residual is Huber-weighted beyond this many metres (Open3D's default)."""
    refine_min_fitness: float = 0.6
    """Accept a refinement only when its inlier fraction (of frame b's valid depth pixels) reaches this..."""
    refine_max_translation: float = 0.05
    """... and it moves the initial pose by at most this many metres ..."""
    refine_max_rotation_deg: float = 5.0
    """... and at most this many degrees."""
    refine_guess_max_translation: float = 0.3
    """Where the base method's pose fails (its refinement rejected, or the geometric check), the motion guess
    (constant velocity; the identity at a segment's start) is refined instead and may move this many metres
    (the geometric check then judges the result) ..."""
    refine_guess_max_rotation_deg: float = 20.0
    """... and this many degrees."""
    track_model: bool = True
    """Frame-to-model tracking (KinectFusion's, Newcombe et al. 2011) on sequences of at least
    ``model_min_sequence_frames``: every frame from one keyframe to the next is tracked by odometry against a
    ray cast of a TSDF of the frames tracked before it, starting from an even share of the keyframe edge's
    motion (learned, refined frame to frame), and fused into it when accepted. The consecutive keyframe edge
    then takes the two keyframes' model poses (and replaces the frame-to-frame skip edge), and the frames
    between keep theirs (relative to the keyframe, composed with its optimised pose). Where a keyframe is not
    tracked, the edge stays frame to frame and the model restarts from that keyframe. Needs ``refine``."""
    model_min_sequence_frames: int = 300
    """Frame-to-model tracking runs on sequences of at least this many frames (0: always). ATE cm (SE3, the
    reconstruct benchmark) without / with it: RedKitchen 1000 frames 3.71 / 2.95 (its ground truth is itself
    KinectFusion's tracking), SUN3D fragment-2 50 frames 0.73 / 0.89, fragment-1 2.20 / 2.33, TUM fr1/desk
    9 frames 0.23 / 0.23, synthetic 120 frames 0.15 / 0.46: it pays where drift builds up over a long
    sequence, not on short clips, and costs about 30% more register time (RedKitchen 92 s against 72 s;
    6.95 fps end to end with it)."""
    model_method: str = "point-to-plane"
    """Frame-to-model tracking: the refinement stages (as ``refine_method``) against the model's ray cast.
    ``hybrid`` lost track on RedKitchen (80 cm ATE, tracking every frame): the cast's colour is too blurred."""
    model_depth_outlier: float = 0.02
    """Frame-to-model tracking: ``refine_depth_outlier`` against the model (``refine_depth_huber`` is half of it).
    A TSDF's silhouettes bulge into the band behind objects; those few pixels, 1-45 cm off, pulled a pose on
    the synthetic room, tracked from the truth, 1.2 cm off at the default 7 cm, 0.2 mm at 2 cm. RedKitchen ATE
    at 2 / 3 / 4 cm (with the skip edges then kept): 3.29 / 3.52 / 3.42 cm."""
    model_min_frames: int = 10
    """Frame-to-model tracking: a model of fewer frames tracks and grows, but its poses are not used (edges
    stay frame to frame, the frames between interpolated): it averages little noise yet, and its ray cast is
    off by up to a voxel (``recon.tsdf``), which with one frame moved a pose 7 mm off on the synthetic room.
    Without this, TUM fr1/desk's 9 frames went from 0.23 to 0.66 cm ATE."""
    model_voxel_size: float = 0.01
    """Frame-to-model tracking: the TSDF's voxel size in metres ..."""
    model_trunc_voxel_multiplier: float = 8.0
    """... its truncation distance in voxels ..."""
    model_weight_threshold: float = 2.0
    """... and the observation weight (frames fused) a voxel needs to be a surface in the ray cast (less while
    the model holds fewer frames)."""
    refine_icp_width: int = 160
    """``icp`` / ``colored-icp`` stages: the clouds are back-projected from depth subsampled to this width."""
    refine_icp_voxels: list[float] = field(default_factory=lambda: [0.02])
    """``icp`` / ``colored-icp`` stages: voxel sizes in metres of the clouds, coarsest first."""
    refine_icp_iterations: list[int] = field(default_factory=lambda: [15])
    """ICP iterations per voxel size (the last repeats for extra sizes)."""
    refine_icp_distance: float = 1.5
    """ICP correspondence distance as a multiple of the voxel size."""
    refine_icp_lambda_geometric: float = 0.968
    """``colored-icp``: weight of the geometric term against the photometric one (Open3D's default)."""
    min_overlap: float = 0.3
    """Geometric check of every edge: fraction of frame b's depth that agrees with frame a's under the pose
    (``recon.loops.depth_overlap`` with the ``loops`` tolerances); below it the pair counts as failed."""
    max_residual: float = 0.05
    """Geometric check: median depth disagreement in metres above which the pair counts as failed."""
    overlap_stride: int = 8
    """Pixel stride of the geometric check and of the information matrix's points (8: 4800 points at
    640 x 480, about 5 ms; stride 4 took 17 ms here)."""
    sigma_translation: float = 0.01
    """Edge noise, metres: a refined edge's information is the mean point-to-point J^T J of its agreeing depth
    points divided by this squared (so a well-spread cloud gives this translation sigma)."""
    sigma_translation_unrefined: float = 0.03
    """The same for an edge whose refinement was off or rejected (the learned model alone, 96 x 128)."""
    bridge_sigma_translation: float = 0.2
    """A failed consecutive pair is bridged by constant velocity with this translation sigma, metres ..."""
    bridge_sigma_rotation_deg: float = 10.0
    """... and this rotation sigma, degrees (weak: any real edge over the gap outweighs it)."""
    lost_after_frames: int = 60
    """A run of more than this many frames without a registered keyframe pair (failures, frames without depth)
    ends a segment: the next usable keyframe starts a new one (see ``recon.pipeline``: the largest segment is
    reconstructed, the others are reported). A failure before a segment's first registered pair ends it too
    (there is no motion to bridge with)."""
    intermediate: str = "interpolate"
    """Poses of the frames between keyframes: ``interpolate`` (between the optimised keyframe poses, by
    timestamp: linear in translation, slerp in rotation) or ``odometry`` (RGB-D odometry to the previous
    keyframe, composed with its optimised pose; interpolation where it fails) for the frames that frame-to-model
    tracking (``track_model``) did not already place."""


@dataclass
class ExportConfig:
    """The export stage: which extra files to write beside mesh.ply, the trajectories and the report."""

    glb: bool = False
    """Also write mesh.glb (through trimesh)."""
    obj: bool = False
    """Also write mesh.obj (through trimesh)."""
    plot: bool = True
    """Write trajectory.png (top view; estimate vs ground truth where present, coloured by error)."""
    rpe_delta: int = 1
    """RPE step in frames for report.json."""
    mcap: bool = False
    """Also write results.mcap: poses on /tf, trajectories, images, calibration and mesh as Foxglove messages
    (``recon.io.mcap_results``; needs the mcap extra)."""
    mcap_image_every: int = 5
    """results.mcap: the colour image (and calibration) of every n-th reconstructed frame."""


@dataclass
class RunConfig:
    """How ``recon run`` executes (no effect on results)."""

    num_threads: int = 1
    """torch threads for the learned model (0 = torch's default). One thread registered a pair in 98 ms on the
    2-core machine, two threads in 616 ms: Open3D's odometry and fusion (and anything else) use the other core."""
    frame_cache: int = 32
    """Decoded full-resolution frames kept in memory per stage (about 2 MB each at 640 x 480)."""


@dataclass
class Config:
    """The whole configuration; each section belongs to one stage."""

    input: InputConfig = field(default_factory=InputConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    optimize: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    register: RegisterConfig = field(default_factory=RegisterConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    run: RunConfig = field(default_factory=RunConfig)


def _schema() -> Any:
    return OmegaConf.structured(Config)


PRECISIONS = ("auto", "float32", "bfloat16")
"""Values of ``model.precision`` (resolved by ``recon.model.precision.compute_dtype``)."""

RENAMED: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "model.autocast_bf16": ("model.precision", lambda on: "auto" if on else "float32"),
}
"""Keys renamed in this release: old dotted key -> (new key, old value -> new value). Read with a warning."""


def load_config(files: list[Path] | tuple[Path, ...] = (), overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Defaults, then each YAML file in order, then ``section.key=value`` overrides.

    Raises ConfigError (naming the file or key) on unknown keys, bad types or unreadable files. A key of
    ``RENAMED`` is read as its new key with a one-line deprecation warning.
    """
    merged = _schema()
    for path in files:
        path = Path(path)
        try:
            loaded = OmegaConf.load(path)
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except Exception as exc:  # yaml parse errors come in several types
            raise ConfigError(f"{path}: not valid YAML ({exc.__class__.__name__})") from None
        try:
            merged = OmegaConf.merge(merged, _upgrade(loaded, str(path)))
        except OmegaConfBaseException as exc:
            raise ConfigError(f"{path}: {_short(exc)}") from None
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item}: expected section.key=value")
        try:
            merged = OmegaConf.merge(merged, _upgrade(OmegaConf.from_dotlist([item]), f"--set {item}"))
        except OmegaConfBaseException as exc:
            raise ConfigError(f"--set {item}: {_short(exc)}") from None
    config: Config = OmegaConf.to_object(merged)  # type: ignore[assignment]
    if config.input.color_registration in ("False", "false"):  # YAML 1.1 reads a bare `off` as a boolean
        config.input.color_registration = "off"
    if config.model.precision not in PRECISIONS:
        raise ConfigError(f"model.precision={config.model.precision!r}: expected one of {', '.join(PRECISIONS)}")
    return config


def _upgrade(loaded: Any, source: str) -> Any:
    """``loaded`` (a DictConfig) with every renamed key moved to its new name, warning once per key."""
    if not any(OmegaConf.select(loaded, old, default=None) is not None for old in RENAMED):
        return loaded
    tree = OmegaConf.to_container(loaded)
    for old, (new, convert) in RENAMED.items():
        *path, key = old.split(".")
        parent = _subtree(tree, path, create=False)
        if parent is None or key not in parent:
            continue
        logger.warning("%s: %s is deprecated, read as %s (rename it; it will stop working)", source, old, new)
        value = convert(parent.pop(key))
        *new_path, new_key = new.split(".")
        _subtree(tree, new_path, create=True).setdefault(new_key, value)
    return OmegaConf.create(tree)


def _subtree(tree: dict, path: list[str], create: bool) -> dict | None:
    """The dict at ``path`` in ``tree`` (created where missing when ``create``), else None."""
    for name in path:
        if not isinstance(tree.get(name), dict):
            if not create:
                return None
            tree[name] = {}
        tree = tree[name]
    return tree


def _short(exc: OmegaConfBaseException) -> str:
    return str(exc).splitlines()[0]


def config_dict(config: Config) -> dict[str, Any]:
    """Plain nested dict of a config (for reports and hashing)."""
    return OmegaConf.to_container(OmegaConf.structured(config), resolve=True)  # type: ignore[return-value]


def to_yaml(config: Config | None = None) -> str:
    """YAML text of a config (the defaults when None); what ``recon config dump`` prints."""
    return OmegaConf.to_yaml(OmegaConf.structured(config if config is not None else Config()))
