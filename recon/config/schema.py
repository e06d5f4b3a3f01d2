"""The configuration schema: one dataclass per section, defaults in code, choices as ``Literal`` types.

Each docstring says what a key does; why a default is what it is is in the benchmark READMEs (``pipelines/``).
Values are checked once, when the configuration is loaded (``recon.config.load``). The ``register`` section's
dataclasses are in ``recon.config.register``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from recon.config.register import RegisterConfig

Precision = Literal["auto", "float32", "bfloat16"]
PRECISIONS: tuple[str, ...] = get_args(Precision)
"""Values of ``model.precision`` (resolved by ``recon.model.precision.compute_dtype``)."""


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
    undistort: bool = False
    """Resample frames whose intrinsics carry lens distortion onto a pinhole camera (``recon.stages.undistort``).
    Off by default: TUM's images, the recordings that carry distortion, were registered by the OpenNI driver, and
    undistorting them made tum-fr1-desk-9 worse (see ``pipelines/reconstruct/README.md``)."""
    color_registration: str = "auto"
    """Colour-to-depth registration (``recon.stages.colorreg``): ``auto`` (fitted on ``color_registration_frames``
    frames, applied when it lines colour edges up with depth edges clearly better than the recording as stored),
    ``off``, or ``scale,shift_x,shift_y,baseline_x`` (pixels, metres) to apply those numbers."""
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

    Options ending in ``_train`` / ``_test`` apply during training / inference separately, as the paper ablates them
    (Sec. 5.3). Architecture fields are stored in every checkpoint, which only loads into the same architecture."""

    image_height: int = 96
    image_width: int = 128
    """Input size the frames are resized to (the paper: 128 x 128). Must be divisible by ``coarse_factor``."""
    feature_dim: int = 32  # F, features per pixel (the paper: 32)
    encoder_width: int = 32  # channels inside the encoder (the paper's ResNet-18 layer1: 64; 32 is cheaper on CPU)
    encoder_shared_blocks: bool = True  # the first residual stage reused as the second (the original layer2 = layer1)
    precision: Precision = "auto"
    """The encoder's and matching shortlist's precision: ``auto`` (bfloat16 where the CPU has it natively, else float32:
    emulated bf16 is far slower), ``float32`` or ``bfloat16`` (``recon.model.precision``)."""
    num_correspondences: int = 400
    """k, correspondences kept, half from each direction."""
    ratio_test_train: bool = True
    ratio_test_test: bool = True
    """Weigh by Lowe's ratio (w = 1 - D1 / D2); off: w = 1 - D1 (feature distance only, the ablation)."""
    matching_train: Literal["full", "coarse_to_fine", "random_grid"] = "coarse_to_fine"
    matching_test: Literal["full", "coarse_to_fine", "random_grid"] = "coarse_to_fine"
    """``full`` (exact, all against all), ``coarse_to_fine`` (a shortlist of pooled cells, then exact among their
    pixels) or ``random_grid`` (exact on a random stride-2 subset)."""
    coarse_factor: int = 4
    coarse_candidates: int = 16
    """``coarse_to_fine``: the pooling factor of the coarse grid, and the cells shortlisted per source cell."""
    randomized_train: bool = True
    randomized_test: bool = True
    """Randomized optimisation (t subsets, lowest weighted residual wins); off: one fit on all k."""
    subsets_train: int = 10
    subsets_test: int = 100
    subset_size_train: int = 80
    subset_size_test: int = 80  # correspondences per subset (the paper trains with 10 x 80 and tests with 100 x 20)
    refit_threshold_train: float = 0.0
    refit_threshold_test: float = 0.1
    """After the randomized optimisation, refit on the correspondences within this many metres of the chosen
    pose, then within half and a quarter of it; 0 = off, the paper (``recon.model.procrustes.refit_inliers``)."""
    subset_selection: Literal["squared", "distance"] = "distance"
    """The best subset fit by ``squared`` (the paper's Eq. 4: weighted squared residual over all k) or ``distance``
    (weighted mean distance; robust to gross outliers, see procrustes.py)."""
    estimator_test: Literal["subsets", "ransac"] = "ransac"
    ransac_hypotheses: int = 500
    """Inference: the pose before the refit by RANSAC (this many samples of 3 correspondences drawn by weight, support
    within ``inlier_threshold``; ``procrustes.ransac_procrustes``) or the paper's ``subsets``; training: subsets."""
    second_motion_gain: float = 0.05
    """Inference: RANSAC again over the correspondences the pose leaves out where they and their fit hold a tenth of
    the weight (a second motion: a person walking through); it wins where the depth agrees on this much more of the
    surface b sees (``recon.check``'s ``area_overlap``: a walker near the camera can hold most matches and a quarter of
    the pixels, but little of the surface). 0: off."""
    render_mode: Literal["other", "joint"] = "other"
    """``other``: render each view from the other view's cloud (the paper); ``joint``: both clouds (ablation)."""
    render_radius: float = 2.0  # splat radius, pixels
    render_depth_tau: float = 0.05
    """Soft z-buffer temperature in metres: a point this far behind the nearest one weighs e^-1 as much."""
    loss_rgb: float = 1.0
    loss_depth: float = 1.0
    loss_corr: float = 0.1
    roll_search_test: list[float] = field(default_factory=lambda: [-45.0, -20.0, 20.0, 45.0])
    roll_search_below: float = 0.2
    roll_search_accept: float = 0.1
    """Inference: below a confidence of ``roll_search_below`` view b is also registered rolled by each of these
    angles (degrees); a rolled pose of ``roll_search_accept`` or more replaces it if more confident ([] = off)."""
    min_valid_points: int = 400  # inference: fewer valid-depth pixels at the model's size fail the pair
    min_correspondences: int = 20  # inference: fewer correspondences with a positive weight fail the pair
    inlier_threshold: float = 0.05
    """Inference: residual (metres) under which a correspondence counts for the confidence."""
    seed: int = 0
    """Seed of the random subsets at inference (so a pair always gets the same answer)."""


@dataclass
class TrainConfig:
    """Unsupervised training (Sec. 4 of the paper): pairs a fixed frame gap apart, Adam, no pose labels."""

    steps: int = 100
    """The most steps of ``recon run``'s train stage (fine-tuning the shipped model on the sequence itself) and the
    steps of ``recon train``; ``configs/cpu.yaml`` and ``configs/paper.yaml`` train from scratch."""
    budget: float = 0.2
    """``recon run``: the train stage's time budget as a fraction of a lower bound of the other stages' time
    (frames x the measured seconds to decode and fuse one; ``recon.train.budget``); 0 = no time limit."""
    min_steps: int = 20
    """``recon run``: a budget that buys fewer steps than this (or than ``steps``) trains nothing."""
    adopt_min_gain: float = 0.02
    """``recon run``: the adapted weights replace the starting ones only when they lower the mean test-time loss of the
    sequence's held-back pairs (no ground truth) by this fraction or more and do not lower their check pass rate."""
    batch_size: int = 2
    """Pairs per step (the paper: 8, in ``configs/paper.yaml``)."""
    lr: float = 1e-4
    beta1: float = 0.9
    beta2: float = 0.99
    frame_gap: int = 20
    """Frames between the two views of a training pair. ``recon run`` takes it as the longest gap tried: the
    first of it, its half, its quarter, ... at which the starting model's pairs pass the geometric check."""
    gap_jitter: int = 0
    """Draw each pair's gap uniformly from [frame_gap - gap_jitter, frame_gap + gap_jitter]."""
    roll_deg: float = 0.0
    """Augmentation: view b of each pair rolled about its principal point by a uniform angle in [-roll_deg,
    roll_deg] (an exact camera roll, ``recon.model.augment``), so the model sees large in-plane rotations."""
    photometric: float = 0.0
    """Augmentation: brightness and contrast of each view as the model sees it (not the losses), up to 1 +- this."""
    blur_probability: float = 0.0
    """Augmentation: the chance that a view reaches the model blurred (Gaussian, sigma 1 pixel)."""
    min_agreement: float = 0.0
    """A pair counts in the losses only where both renders agree with the recorded depth (the check's tolerance) on
    at least this share of their pixels: its alignment is right (``recon.model.losses``); 0 = every pair (paper)."""
    seed: int = 0
    device: str = "auto"  # auto (CUDA when present), cpu or cuda[:N]
    num_threads: int = 1  # CPU threads for torch; 0 = torch's default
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
    """Pose-graph optimisation (``recon.stages.optimize``): a GTSAM Pose3 graph, robust to wrong loop closures."""

    robust: Literal["gnc", "cauchy", "none"] = "gnc"
    """How loop edges are treated: ``gnc`` (graduated non-convexity, truncated least squares, trusted edges
    as known inliers), ``cauchy`` (Cauchy kernel on loop edges) or ``none`` (every edge Gaussian)."""
    include_loops: bool = True
    """False: leave loop edges out (odometry and bridge edges only)."""
    inlier_probability: float = 0.99
    """Inlier threshold, a chi-square probability (6 dof): a loop whose squared whitened residual exceeds it is out."""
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
    disconnected: Literal["error", "anchor"] = "error"
    """Nodes not linked to node 0 by odometry or bridge edges: ``error`` (ValueError) or ``anchor`` (keep each
    such component at its initial poses with a prior on its first node)."""


@dataclass
class FuseConfig:
    """TSDF fusion (``recon.stages.fuse``): Open3D ``VoxelBlockGrid`` integration and mesh extraction."""

    voxel_size: float = 0.01
    """Voxel edge in metres."""
    block_resolution: int = 8
    """Voxels per block edge (8 or 16)."""
    block_count: int = 20000
    """Blocks allocated up front (``block_resolution^3`` voxels of 20 bytes each); the hash map doubles when full."""
    trunc_voxel_multiplier: float = 8.0
    """Truncation band in voxels (8 x 1 cm = 8 cm)."""
    moving_neighbours: list[int] = field(default_factory=lambda: [5, 10, 20, 40])
    """Pixels that the frames this many before and after see through are moving things, not fused (``recon.dynamic``;
    empty = off, the mesh's ghost cut too): near frames find fast movers, far ones the slow (still there 10 on)."""
    moving_tolerance: float = 0.1
    """... seen through: the other frame's depth lies this many metres (or 5% of the distance) beyond the pixel."""
    depth_min: float = 0.1
    depth_max: float = 3.0
    """Depth outside [depth_min, depth_max] metres is ignored."""
    every_kth: int = 1
    """Integrate every k-th frame only ..."""
    still_motion: float = 0.01
    """... but one whose camera moved less than this (metres, and x 100 degrees) since the last frame fused, never
    two in a row, a view the TSDF already holds, with the weight threshold scaled by the share fused (0: off) ..."""
    width: int = 320
    """... subsampled to this width (``recon.odometry.subsample_frame``; 0: as they are)."""
    weight_threshold: float = 3.0
    """Mesh only voxels observed at least this many times; where fewer than twice this many frames are fused, by at
    least half of them (so a recording of three keyframes still gives a mesh)."""
    min_fragment_triangles: int = 100
    """Drop connected mesh pieces with fewer triangles than this (0 = keep all)."""
    min_fragment_fraction: float = 0.0
    """Also drop pieces smaller than this fraction of the largest piece's triangles (0 = off)."""
    device: str = "CPU:0"
    """Open3D device (``CPU:0`` or ``CUDA:0``)."""


@dataclass
class LoopConfig:
    """Loop closures (``recon.stages.loops``): candidates by appearance and by proximity in the current pose
    estimate, each registered by the register stage's refined method and passed by the one geometric check
    (``register.check``)."""

    enabled: bool = True
    min_keyframe_gap: int = 6
    """Candidates join keyframes at least this many keyframes apart (not frames: a keyframe-only recording gets loops
    over as many edges as 30 fps video, 30 frames there), beyond the neighbours odometry and skip edges link."""
    appearance_top_k: int = 3  # appearance candidates per keyframe: its k most similar beyond the gap (0 = off)
    appearance_min_similarity: float = 0.85
    """Cosine similarity of the global descriptors below which no appearance candidate is made (calibrated for
    ``recon.stages.loops.descriptors.appearance_descriptor``)."""
    proximity_radius: float = 0.5
    """Proximity candidates: camera centres within this many metres in the current estimate (0 = off)."""
    proximity_max_angle_deg: float = 30.0  # ... and optical axes within this many degrees of each other
    proximity_rank: Literal["distance", "drift"] = "drift"
    """Proximity candidates' order: ``distance`` or ``drift`` (distance / sqrt(frames between): long excursions)."""
    max_candidates: int = 200
    """At most this many candidates in all, taken alternately from the best appearance and proximity ones."""
    candidates_per_keyframe: float = 0.5  # ... and at most this many per keyframe (0 = off): follows the length
    min_confidence: float = 0.3  # a loop's registration confidence (inlier ratio) must reach this
    max_estimate_translation: float = 0.0
    """Reject a loop whose pose differs from the estimate's by more than this, metres (0 = off: loops fix drift)."""
    max_estimate_rotation_deg: float = 0.0  # the same for rotation, degrees (0 = off)
    batch_size: int = 8  # candidates per ``register_many`` call (methods that batch, e.g. ``learned`` on a GPU)
    guess_from_estimate: bool = True
    """Refine the current (chained) estimate's relative pose of a candidate (within ``register.refine.guess_max_*``)
    and check it like any other; the pairwise method's pose only where that fails (False: the method's only)."""
    fallback: Literal["auto", "always", "never"] = "auto"
    """``register.fallback_method`` for candidates whose pose fails too; ``auto``: for a keyframe-only recording
    (frames 0.1 s apart or more: ``stages.loops.loops_need_fallback``), whose loops correct most of its drift."""
    roll_search: bool = False
    """The learned method's roll search (``model.roll_search_test``) for loop candidates too (most that reach it do
    not overlap: 5-7 s more on the kitchen, nothing gained; the refined estimate above is roll-agnostic)."""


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
    """Also write results.mcap: poses on /tf, trajectories, images, calibration, mesh (Foxglove; the mcap extra)."""
    mcap_image_every: int = 5
    """results.mcap: the colour image (and calibration) of every n-th reconstructed frame."""


@dataclass
class RunConfig:
    """How ``recon run`` executes (no effect on results)."""

    num_threads: int = 1
    """torch threads for the learned model (0 = torch's default); Open3D's odometry and fusion use the other core."""
    frame_cache: int = 32
    """Decoded full-resolution frames kept in memory per stage (about 2 MB each at 640 x 480)."""
    held_frames_mb: int = 512
    """MiB of frames held at the fuse stage's width from their first decode for it (0: it decodes them again)."""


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
