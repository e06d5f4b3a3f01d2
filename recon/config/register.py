"""The ``register`` section of the configuration: keyframes, refinement, tracking, the geometric check, noise.

Split from ``recon.config.schema`` (which nests ``RegisterConfig`` as ``Config.register``) to keep each module
readable; the same conventions hold: each docstring says what a key does, the benchmark READMEs why.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

RefineStage = str
"""One or more of ``REFINE_STAGES`` joined by ``+`` (checked at load time)."""

REFINE_STAGES = ("point-to-plane", "hybrid", "icp", "colored-icp")
"""Refinement stages: Open3D tensor RGB-D odometry (``point-to-plane``, ``hybrid``) or multi-scale ICP on
voxel-downsampled clouds (``icp`` point-to-plane, ``colored-icp``)."""


@dataclass
class KeyframeConfig:
    """``register.keyframes``: which frames are keyframes."""

    policy: Literal["adaptive", "every_n", "motion"] = "adaptive"
    """``adaptive``: as many frames between keyframes (up to ``every``) as keep the last pair's motion within
    ``translation`` / ``rotation_deg`` (shrinking past 1.5x of them; halved after a failed pair; a pair that fails,
    does not converge or moves past 1.5x is refused for a closer frame: ``KeyframeSelector``), so 30 fps video keeps
    every ``every``-th frame and far-apart frames are registered frame to frame; ``every_n``: every ``every``-th
    frame; ``motion``: a new keyframe when the motion tracked by RGB-D odometry since the last one exceeds
    ``translation`` / ``rotation_deg`` or its depth overlap drops below ``min_overlap``."""
    every: int = 5
    """``every_n``: frames between keyframes; ``adaptive``: the most frames between keyframes."""
    translation: float = 0.10
    """``adaptive``, ``motion``: the most camera motion between keyframes, metres."""
    rotation_deg: float = 10.0
    """``adaptive``, ``motion``: the most rotation between keyframes, degrees."""
    min_overlap: float = 0.6
    """``motion``: a frame whose depth overlap with the last keyframe falls below this starts a new one."""
    max_gap: int = 30
    """``motion``: at most this many frames between keyframes."""
    min_depth_pixels: int = 1000
    """A frame with fewer valid depth pixels (own resolution) is no keyframe; a scheduled one moves to the next."""


@dataclass
class IcpConfig:
    """``register.refine.icp``: the ``icp`` / ``colored-icp`` refinement stages."""

    width: int = 160
    """The clouds are back-projected from depth subsampled to this width."""
    voxels: list[float] = field(default_factory=lambda: [0.02])
    """Voxel sizes in metres of the clouds, coarsest first."""
    iterations: list[int] = field(default_factory=lambda: [15])
    """ICP iterations per voxel size (the last repeats for extra sizes)."""
    distance: float = 1.5
    """Correspondence distance as a multiple of the voxel size."""
    lambda_geometric: float = 0.968
    """``colored-icp``: weight of the geometric term against the photometric one (Open3D's default)."""


@dataclass
class RefineConfig:
    """``register.refine``: every pairwise pose refined by Open3D (``recon.odometry.refine_pose``)."""

    enabled: bool = True
    """Refine each pairwise pose, initialised from it."""
    method: RefineStage = "hybrid"
    """Refinement stages joined by ``+``, run in order, each from the previous pose: RGB-D odometry
    ``point-to-plane`` or ``hybrid`` (depth + intensity), ICP ``icp`` or ``colored-icp``."""
    width: int = 320
    """Image width for the odometry (narrower images are used as they are); depth subsampled, colour averaged."""
    iterations: list[int] = field(default_factory=lambda: [10, 10, 10, 5])
    """Odometry: Gauss-Newton iterations per pyramid level, coarsest first (one entry per level)."""
    depth_max: float = 3.0
    """Depth beyond this many metres is ignored by the refinement (structured-light depth error grows as its square)."""
    depth_keep: float = 0.5
    """Where less than this fraction of a frame's valid depth lies within ``depth_max``, the pair's limit rises to this
    quantile of the frame's depth (0: never), at most to ``depth_max_far``; model tracking keeps ``depth_max``."""
    depth_max_far: float = 4.0
    """The farthest the odometry's depth limit rises to (``depth_keep``), metres."""
    depth_outlier: float = 0.07
    """Odometry: a pixel pair whose depths differ by more than this many metres is no correspondence ..."""
    depth_huber: float = 0.05
    """... and the depth residual is Huber-weighted beyond this many metres (both Open3D's defaults)."""
    min_fitness: float = 0.6
    """Accept a refinement only when its inlier fraction (of frame b's valid depth pixels) reaches this ..."""
    max_translation: float = 0.05
    """... and it moves the initial pose by at most this many metres ..."""
    max_rotation_deg: float = 5.0
    """... and at most this many degrees."""
    wide: bool = True
    """Pairwise poses (not tracking): a refinement that moves the pose beyond ``max_translation`` /
    ``max_rotation_deg`` is still taken when the geometric check passes after it (a wide-baseline pair whose first
    pose was far off); else the unrefined pose is checked. Off: such a move is rejected."""
    guess_max_translation: float = 0.3
    """Where the base method's pose fails, the motion guess (constant velocity; the identity at a segment's start)
    is refined instead and may move this many metres (the geometric check then judges the result) ..."""
    guess_max_rotation_deg: float = 20.0
    """... and this many degrees."""
    surface_margin: float = 0.03
    """Keyframe pairs' method poses (not motion guesses, not loops): after an odometry refinement, ICP (``icp``) from
    the same start; its pose is taken where the share of frame b's surface agreeing under it
    (``recon.odometry.surface_fitness``) gains this much more than the share of b's depth pixels agreeing (the
    check's overlap) loses. A person near the camera fills many pixels but little surface, and the pixel-weighted
    odometry follows them (``RefinedRegistration._by_surface``). 0 = off."""
    icp: IcpConfig = field(default_factory=IcpConfig)


@dataclass
class TrackingConfig:
    """``register.tracking``: KinectFusion-style frame-to-model tracking (Newcombe et al. 2011).

    Every frame from one keyframe to the next is tracked by odometry against a ray cast of a TSDF of the frames
    tracked before it and fused when accepted; the consecutive keyframe edge then takes the two keyframes' model
    poses. A keyframe that is not tracked keeps its frame-to-frame edge and restarts the model. Needs ``refine``.
    """

    enabled: bool = True
    """Track against the model on sequences of at least ``min_sequence_frames``."""
    min_sequence_frames: int = 300
    """Frame-to-model tracking runs on sequences of at least this many frames (0: always)."""
    method: RefineStage = "point-to-plane"
    """The refinement stages (as ``refine.method``) against the model's ray cast (too blurred for ``hybrid``)."""
    depth_outlier: float = 0.02
    """``refine.depth_outlier`` against the model (Huber at half of it): a TSDF's silhouettes bulge behind objects."""
    min_frames: int = 10
    """A model of fewer frames tracks and grows, but its poses are not used yet."""
    every: int = 1
    """Track and fuse every ``every``-th frame between keyframes (and every keyframe); the others are interpolated."""
    fuse_every: int = 2
    """A mature model (``min_frames``) fuses every ``fuse_every``-th tracked frame (1: all): at 30 fps the next frame
    adds little it lacks, and fusing is a third of a tracked frame's time (``pipelines/reconstruct/README.md``)."""
    width: int = 160
    """The tracking's image width (the model's ray cast, the odometry, the model's integration)."""
    iterations: list[int] = field(default_factory=lambda: [10, 10, 10, 15])
    """The tracking odometry's ``refine.iterations`` (15 at the finest level: faster motion needs them to converge)."""
    voxel_size: float = 0.01
    """The model TSDF's voxel size in metres ..."""
    trunc_voxel_multiplier: float = 8.0
    """... its truncation distance in voxels ..."""
    weight_threshold: float = 2.0
    """... and the observation weight a voxel needs to be a surface in the ray cast (less in a younger model)."""


@dataclass
class CheckConfig:
    """``register.check``: the one geometric check of every edge, keyframe pairs and loop closures alike
    (``recon.check``): frame b's depth moved into frame a by the pose must agree with a's depth."""

    min_overlap: float = 0.3
    """Fraction of frame b's sampled valid depth that lands on agreeing depth in frame a; below it the pair fails."""
    max_residual: float = 0.05
    """Median depth disagreement in metres above which the pair fails."""
    depth_tolerance: float = 0.04
    """Depth agreement: |difference| <= max(this many metres, ``depth_tolerance_rel`` * depth)."""
    depth_tolerance_rel: float = 0.03
    stride: int = 8
    """Pixel stride of the check and of the information matrix's points (8: 4800 points at 640 x 480)."""


@dataclass
class NoiseConfig:
    """``register.noise``: the edges' noise model for the pose graph."""

    translation: float = 0.01
    """Metres: a refined edge's information is the mean point-to-point J^T J of its agreeing depth points divided
    by this squared (so a well-spread cloud gives this translation sigma)."""
    translation_unrefined: float = 0.03
    """The same for an edge whose refinement was off or rejected (the pairwise method alone)."""
    bridge_translation: float = 0.2
    """A failed consecutive pair is bridged by constant velocity with this translation sigma, metres ..."""
    bridge_rotation_deg: float = 10.0
    """... and this rotation sigma, degrees (weak: any real edge over the gap outweighs it)."""


@dataclass
class RegisterConfig:
    """The register stage (``recon.stages.register``): keyframes, pairwise edges between them, geometric
    refinement and check, bridging of failed pairs, and the poses of the frames between keyframes."""

    method: str = "learned"
    """Pairwise method (a ``recon.pairwise`` name) for keyframe edges and loop closures, e.g. ``sift-refit``."""
    checkpoint: str = ""
    """``learned`` only: a ``model.pt`` path; empty = the train stage's adapted model, or the shipped weights
    when ``train.steps=0``; ``random-init`` = the untrained network (seed ``model.seed``)."""
    fallback_method: str = "sift-refit"
    """A second pairwise method (``recon.pairwise``) for the keyframe pairs whose first pose is not both refined and
    passing the check, before the motion guess and the bridge; ``none`` = no fallback. Each edge names its winner."""
    skip_edges: bool = True
    """Also register keyframes k and k + 2 (judged by the robust solver like loops; rescue a blurred keyframe)."""
    lost_after_frames: int = 60
    """A run of more than this many frames without a registered keyframe pair ends a segment: the next usable
    keyframe starts a new one (the largest segment is reconstructed, the others are reported)."""
    intermediate: Literal["interpolate", "odometry"] = "interpolate"
    """Poses of the frames between keyframes that tracking did not place: ``interpolate`` (between the optimised
    keyframe poses, by timestamp) or ``odometry`` (RGB-D odometry to the previous keyframe; interpolation where
    it fails)."""
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    check: CheckConfig = field(default_factory=CheckConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
