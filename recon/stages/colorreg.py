"""Colour-to-depth registration: find and undo the offset between a recording's colour and depth images.

Kinect v1 recordings stored raw (7-Scenes among them) hold colour and depth from two cameras that were never
registered to each other: the colour camera has a shorter focal length (about 525 vs 585 px) and sits about
2.5 cm beside the depth camera. Every consumer here (the learned model's feature clouds, RGB-D odometry's
photometric term, the fused mesh's colours) reads the colour at the depth pixel, so an unregistered pair biases
the trajectory (on 7-Scenes RedKitchen it shrank by 4%) and smears texture across depth edges.

Model, for depth pixel p = (u, v) with depth z (metres) and the depth camera's principal point c and focal
length f_x (the sequence's intrinsics), the colour image is read at

    p_color = c + s (p - c) + (shift_x, shift_y) + (s f_x b_x / z, 0)

s: colour over depth focal length; shift: principal-point offset in pixels; b_x: the colour camera's offset
along the depth camera's x axis in metres (the parallax). The rotation between the two cameras is neglected.
``estimate_color_registration`` fits the four numbers by maximising the correlation between depth edges and
colour edges over a few frames (coarse grid, then pattern search); depth edges are occlusion boundaries only,
since a slanted plane's steady depth gradient has no colour edge on it, and ``register_color`` resamples a colour
image onto the depth image's pixels.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Iterable
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from recon.types import Intrinsics

__all__ = [
    "ColorRegistration",
    "ColorRegistrationEstimate",
    "estimate_color_registration",
    "register_color",
]

logger = logging.getLogger(__name__)

_ANALYSIS_WIDTH = 320
"""Frames are analysed at this width (half of 640 x 480): 4x cheaper, and edges a few pixels wide anyway."""
_MIN_WIDTH = 120
"""Narrower images are not analysed: too few edges for the correlation to mean anything."""
_MIN_SCORE = 0.15
"""An estimate scoring below this is never applied (random colour on random depth reached 0.11 on one frame)."""
_EDGE_BLUR_PX = 2.0
_DEPTH_JUMP = 0.05
"""Relative depth step between neighbouring pixels that makes an occlusion edge."""
_MARGIN = 0.1
"""Fraction of the image at each border left out of the score (resampling replicates the border there)."""


@dataclass(frozen=True)
class ColorRegistration:
    """Where the colour image is read for each depth pixel (see the module docstring). Pixels at the sequence's
    own resolution; ``baseline_x`` in metres. The default is the identity (colour already registered)."""

    scale: float = 1.0
    shift_x: float = 0.0
    shift_y: float = 0.0
    baseline_x: float = 0.0

    @property
    def is_identity(self) -> bool:
        return (self.scale, self.shift_x, self.shift_y, self.baseline_x) == (1.0, 0.0, 0.0, 0.0)

    def color_coordinates(self, depth: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
        """(map_x, map_y): (H, W) float32 colour-image coordinates of each depth pixel, for ``cv2.remap``.

        depth: (H, W) metres, 0 = invalid; invalid pixels take the parallax of the valid depth around them.
        """
        inverse_depth = _filled_inverse_depth(depth) if self.baseline_x != 0.0 else None
        return self._coordinates(depth.shape, intrinsics, inverse_depth)

    def _coordinates(
        self, shape: tuple[int, ...], intrinsics: Intrinsics, inverse_depth: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """``color_coordinates`` from a precomputed ``_filled_inverse_depth`` (None: no parallax term)."""
        h, w = shape
        sx, sy = w / intrinsics.width, h / intrinsics.height
        cx, cy, fx = intrinsics.cx * sx, intrinsics.cy * sy, intrinsics.fx * sx
        row = (cx + self.scale * (np.arange(w, dtype=np.float32) - cx) + self.shift_x * sx).astype(np.float32)
        col = (cy + self.scale * (np.arange(h, dtype=np.float32) - cy) + self.shift_y * sy).astype(np.float32)
        map_y = np.repeat(col[:, None], w, axis=1)
        if self.baseline_x == 0.0 or inverse_depth is None:
            return np.repeat(row[None, :], h, axis=0), map_y
        map_x = inverse_depth * np.float32(self.scale * fx * self.baseline_x)
        map_x += row[None, :]
        return map_x, map_y


@dataclass(frozen=True)
class ColorRegistrationEstimate:
    """The fitted registration, its edge correlation score, that of the identity, and whether it is used."""

    registration: ColorRegistration
    score: float
    identity_score: float
    applied: bool
    frames: tuple[int, ...]

    def as_dict(self) -> dict[str, object]:
        return {
            **asdict(self.registration),
            "score": self.score,
            "identity_score": self.identity_score,
            "applied": self.applied,
            "frames": list(self.frames),
        }


def register_color(
    color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, registration: ColorRegistration
) -> np.ndarray:
    """Colour resampled onto the depth image's pixels: (H, W, 3) uint8, the depth image's size.

    color: (Hc, Wc, 3) uint8 as recorded; depth: (H, W) float32 metres (0 invalid) at the intrinsics'
    resolution. Colour read outside the colour image repeats its border.
    """
    if registration.is_identity:
        return color
    map_x, map_y = registration.color_coordinates(depth, intrinsics)
    if color.shape[:2] != depth.shape:
        map_x = map_x * np.float32(color.shape[1] / depth.shape[1])
        map_y = map_y * np.float32(color.shape[0] / depth.shape[0])
    return cv2.remap(color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _filled_inverse_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 1 / depth, with holes filled from the valid depth of a coarse (1/8) grid around them."""
    valid = depth > 0
    h, w = depth.shape
    small = (max(w // 8, 1), max(h // 8, 1))
    total = cv2.resize(depth.astype(np.float32, copy=False), small, interpolation=cv2.INTER_AREA)  # 0 where invalid
    count = cv2.resize(valid.astype(np.float32), small, interpolation=cv2.INTER_AREA)
    mean = float(total.sum() / count.sum()) if count.sum() > 0 else 2.0
    coarse = np.where(count > 0, total / np.maximum(count, 1e-6), mean)
    inverse = cv2.resize((1.0 / coarse).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    np.reciprocal(depth.astype(np.float32, copy=False), out=inverse, where=valid)
    return inverse


def _depth_edges(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 occlusion edges: 1 where the depth jumps by more than ``_DEPTH_JUMP`` of itself between
    neighbours (a slanted plane's steady gradient is no edge), blurred; 0 next to holes."""
    valid = depth > 0
    log_depth = np.log(np.where(valid, depth, 1.0)).astype(np.float32)
    jump = (
        np.maximum(
            np.abs(cv2.Sobel(log_depth, cv2.CV_32F, 1, 0, ksize=3)),
            np.abs(cv2.Sobel(log_depth, cv2.CV_32F, 0, 1, ksize=3)),
        )
        / 4.0
    )
    edges = (jump > _DEPTH_JUMP) & (cv2.erode(valid.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)
    return cv2.GaussianBlur(edges.astype(np.float32), (0, 0), _EDGE_BLUR_PX)


def _color_edges(color: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey-level gradient magnitude of an RGB uint8 image."""
    grey = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    grad = np.hypot(cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3))
    return cv2.GaussianBlur(grad, (0, 0), _EDGE_BLUR_PX)


@dataclass
class _Analysis:
    """One frame at analysis resolution: depth edges, colour edges, filled inverse depth (for the parallax,
    computed once for every candidate registration) and the score's interior window."""

    depth_edges: np.ndarray
    color_edges: np.ndarray
    inverse_depth: np.ndarray
    window: tuple[slice, slice]

    def warped_color_edges(self, intrinsics: Intrinsics, registration: ColorRegistration) -> np.ndarray:
        """The colour edges read through ``registration`` at each depth pixel."""
        map_x, map_y = registration._coordinates(self.inverse_depth.shape, intrinsics, self.inverse_depth)
        return cv2.remap(self.color_edges, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _analyse(color: np.ndarray, depth: np.ndarray) -> _Analysis:
    h, w = depth.shape
    scale = min(1.0, _ANALYSIS_WIDTH / w)
    size = (max(int(round(w * scale)), 16), max(int(round(h * scale)), 16))
    small_depth = cv2.resize(depth.astype(np.float32), size, interpolation=cv2.INTER_NEAREST)
    small_color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
    mh, mw = int(size[1] * _MARGIN), int(size[0] * _MARGIN)
    return _Analysis(
        _depth_edges(small_depth),
        _color_edges(small_color),
        _filled_inverse_depth(small_depth),
        (slice(mh, size[1] - mh), slice(mw, size[0] - mw)),
    )


def _edge_alignment_score(frames: list[_Analysis], intrinsics: Intrinsics, registration: ColorRegistration) -> float:
    """Mean over frames of the correlation between depth edges and the colour edges read through
    ``registration`` (1 = every depth edge has a colour edge on it)."""
    scores = []
    for frame in frames:
        warped = frame.warped_color_edges(intrinsics, registration)
        a, b = frame.depth_edges[frame.window].ravel(), warped[frame.window].ravel()
        if a.std() > 0 and b.std() > 0:
            scores.append(float(np.corrcoef(a, b)[0, 1]))
    return float(np.mean(scores)) if scores else 0.0


_PARAMS = ("scale", "shift_x", "shift_y", "baseline_x")
_MAX_SHIFT_PX = 12.0
"""Search range of the shifts, pixels at the sequence's resolution (a Kinect's is a few pixels)."""
_SCALES = np.arange(0.85, 1.1001, 0.025)
_BASELINES = np.arange(-0.04, 0.0401, 0.02)
_BOUNDS = {
    "scale": (0.85, 1.1),
    "shift_x": (-_MAX_SHIFT_PX, _MAX_SHIFT_PX),
    "shift_y": (-_MAX_SHIFT_PX, _MAX_SHIFT_PX),
    "baseline_x": (-0.04, 0.04),
}
"""The search never leaves these: beyond them no camera pair is plausible, only a coincidence of edges."""
_FIRST_STEPS = {"scale": 0.0125, "shift_x": 1.0, "shift_y": 1.0, "baseline_x": 0.01}
_LAST_STEPS = {"scale": 0.002, "shift_x": 0.5, "shift_y": 0.5, "baseline_x": 0.004}


def _best_shift(
    frames: list[_Analysis], intrinsics: Intrinsics, scale: float, baseline_x: float
) -> tuple[float, ColorRegistration]:
    """(score, registration) with the best whole-pixel shift for this scale and baseline: the correlation of
    every shift at once by ``cv2.matchTemplate`` (normalised cross-correlation = the score's Pearson r)."""
    base = ColorRegistration(scale, 0.0, 0.0, baseline_x)
    analysis_px = frames[0].inverse_depth.shape[1] / intrinsics.width
    reach = max(int(np.ceil(_MAX_SHIFT_PX * analysis_px)), 1)
    total = None
    for frame in frames:
        warped = frame.warped_color_edges(intrinsics, base)
        rows, cols = frame.window
        search = warped[rows.start - reach : rows.stop + reach, cols.start - reach : cols.stop + reach]
        scores = cv2.matchTemplate(search, frame.depth_edges[frame.window], cv2.TM_CCOEFF_NORMED)
        total = scores if total is None else total + scores
    assert total is not None
    dy, dx = np.unravel_index(int(np.argmax(total)), total.shape)
    # colour read at p + o (analysis pixels) = at scale * o further in the colour image
    shift_x, shift_y = ((d - reach) * scale / analysis_px for d in (dx, dy))
    return float(total[dy, dx]) / len(frames), ColorRegistration(scale, float(shift_x), float(shift_y), baseline_x)


def _pattern_search(
    frames: list[_Analysis], intrinsics: Intrinsics, start: ColorRegistration
) -> tuple[float, ColorRegistration]:
    """Compass search from ``start``: step each parameter both ways, halve the steps when nothing improves."""
    best, best_score = start, _edge_alignment_score(frames, intrinsics, start)
    steps = dict(_FIRST_STEPS)
    while any(steps[p] >= _LAST_STEPS[p] for p in _PARAMS):
        improved = False
        for p, sign in itertools.product(_PARAMS, (1.0, -1.0)):
            if steps[p] < _LAST_STEPS[p]:
                continue
            value = getattr(best, p) + sign * steps[p]
            if not _BOUNDS[p][0] <= value <= _BOUNDS[p][1]:
                continue
            candidate = ColorRegistration(**{**asdict(best), p: value})
            score = _edge_alignment_score(frames, intrinsics, candidate)
            if score > best_score:
                best, best_score, improved = candidate, score, True
        if not improved:
            steps = {p: s / 2 for p, s in steps.items()}
    return best_score, best


def estimate_color_registration(
    frames: Iterable[tuple[np.ndarray, np.ndarray]],
    intrinsics: Intrinsics,
    min_gain: float = 0.4,
    frame_ids: Iterable[int] = (),
) -> ColorRegistrationEstimate:
    """Fit the colour-to-depth registration of a recording from a few of its frames.

    frames: (color (H, W, 3) uint8, depth (H, W) float32 metres) pairs, a handful spread over the recording
    (8 suffice on 7-Scenes). A coarse grid over scale 0.85-1.1 and baselines of +-4 cm, each with its best
    shift within +-12 px, then a pattern search down to 0.2% / 0.5 px / 4 mm. The estimate is ``applied`` only
    when its score beats the identity's by the relative ``min_gain`` (and by 0.02 absolute, and reaches 0.15):
    a registered recording keeps its colour untouched. Images narrower than 120 px are not analysed.
    Measured (8 frames, about 1 s): 7-Scenes RedKitchen 0.25 vs 0.14 at scale 0.906, baseline -2 cm (the
    Kinect's 525 / 585 px and 2.5 cm); SUN3D, registered, within 4% of the identity; TUM fr1 (9 frames,
    registered by the driver) 23% above it with implausible numbers (scale 1.06, 12 px).
    """
    analysed = [_analyse(color, depth) for color, depth in frames]
    identity = ColorRegistration()
    identity_score = _edge_alignment_score(analysed, intrinsics, identity)
    ids = tuple(int(i) for i in frame_ids)
    if not analysed or analysed[0].inverse_depth.shape[1] < _MIN_WIDTH:
        logger.info("colour-to-depth registration: images narrower than %d px, not estimated", _MIN_WIDTH)
        return ColorRegistrationEstimate(identity, identity_score, identity_score, False, ids)
    _, coarse = max(
        (_best_shift(analysed, intrinsics, float(s), float(b)) for s in _SCALES for b in _BASELINES),
        key=lambda scored: scored[0],
    )
    best_score, best = _pattern_search(analysed, intrinsics, coarse)
    if best_score <= identity_score:
        best, best_score = identity, identity_score
    applied = (
        best_score >= identity_score * (1 + min_gain)
        and best_score - identity_score >= 0.02
        and best_score >= _MIN_SCORE
    )
    logger.info(
        "colour-to-depth registration: scale %.4f shift (%.2f, %.2f) px baseline %.4f m, edge correlation %.3f vs "
        "%.3f unregistered: %s",
        best.scale,
        best.shift_x,
        best.shift_y,
        best.baseline_x,
        best_score,
        identity_score,
        "applied" if applied else "not applied",
    )
    return ColorRegistrationEstimate(best, best_score, identity_score, applied, ids)
