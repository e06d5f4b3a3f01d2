"""Decoding the frames of an image-file sequence lazily, and the ``Sequence`` a folder reader returns.

``open_frames`` decodes the first frame once at open time (so a bad sequence fails there, naming the
file) and returns the ``FrameLoader`` that decodes any frame on demand.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence as Files
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from recon.errors import InputError
from recon.geometry import orthonormalize_poses
from recon.io.readers.images import read_color, read_depth
from recon.types import Intrinsics, Sequence, Trajectory

logger = logging.getLogger(__name__)

GroundTruth = tuple[Trajectory | None, np.ndarray | None]
"""(trajectory of the frames with a pose, their (M,) frame indices), or (None, None) without poses."""


def probe_first_frame(
    color_path: Path,
    depth_path: Path,
    depth_scale: float,
    invalid: tuple[int, ...] = (),
    registered: bool = True,
) -> tuple[tuple[int, int], tuple[int, int]]:
    """Decode one frame at open time: ((width, height) of colour, (width, height) of depth).

    Raises InputError for an unreadable image, 8-bit depth, or (when ``registered``) colour and depth of
    different sizes, naming both files. Warns when the median depth suggests a wrong ``depth_scale``.
    """
    color = read_color(color_path)
    depth = read_depth(depth_path, depth_scale, invalid=invalid)
    color_size = (int(color.shape[1]), int(color.shape[0]))
    depth_size = (int(depth.shape[1]), int(depth.shape[0]))
    if registered and color_size != depth_size:
        raise InputError(
            color_path,
            f"colour image is {color_size[0]}x{color_size[1]} but its depth image {depth_path} is "
            f"{depth_size[0]}x{depth_size[1]}",
        )
    valid = depth[depth > 0]
    if valid.size == 0:
        logger.warning("%s: first depth image has no valid pixels", depth_path)
    else:
        median = float(np.median(valid))
        if not 0.1 <= median <= 20.0:
            logger.warning(
                "%s: median depth %.3g m at depth_scale %g; is depth_scale right?", depth_path, median, depth_scale
            )
    return color_size, depth_size


@dataclass(frozen=True)
class FrameLoader:
    """Decodes frame i lazily: colour (H, W, 3) uint8 RGB and depth (H, W) float32 metres (0 = invalid).

    ``size`` (width, height) is what every depth image, and every colour image after resizing, must be;
    ``color_size`` is the raw colour size when colour is resized to ``size`` (cv2.INTER_AREA).
    A picklable callable, so sequences can cross process boundaries.
    """

    colors: tuple[Path, ...]
    depths: tuple[Path, ...]
    depth_scale: float
    size: tuple[int, int]
    color_size: tuple[int, int] | None = None
    invalid: tuple[int, ...] = ()

    def __call__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        raw_size = self.color_size or self.size
        color = read_color(self.colors[i], size=raw_size)
        if raw_size != self.size:
            color = cv2.resize(color, self.size, interpolation=cv2.INTER_AREA)
        depth = read_depth(self.depths[i], self.depth_scale, size=self.size, invalid=self.invalid)
        return color, depth


def sampled_at(times: np.ndarray, timestamps: np.ndarray, tolerance: float, max_gap: float) -> np.ndarray:
    """(N,) bool: the ``timestamps`` (seconds) at which a pose track sampled at ``times`` (increasing) gives a pose.

    A timestamp within ``tolerance`` of a sample has one, so a keyframe-only recording whose poses were taken at its
    own frames keeps them all, however far apart. Any other has one when it lies inside the track's span and not in
    a gap of more than ``max_gap`` seconds between samples (interpolating across it would invent the motion).
    """
    times, timestamps = np.asarray(times, dtype=np.float64), np.asarray(timestamps, dtype=np.float64)
    if len(times) == 0:
        return np.zeros(len(timestamps), dtype=bool)
    if len(times) == 1:
        return np.abs(timestamps - times[0]) <= tolerance
    hi = np.clip(np.searchsorted(times, timestamps), 1, len(times) - 1)
    lo = hi - 1
    nearest = np.minimum(np.abs(times[lo] - timestamps), np.abs(times[hi] - timestamps))
    inside = (timestamps >= times[0]) & (timestamps <= times[-1])
    return (nearest <= tolerance) | (inside & (times[hi] - times[lo] <= max_gap))


def ground_truth_from_poses(timestamps: np.ndarray, poses: list[np.ndarray | None]) -> GroundTruth:
    """Ground truth from per-frame (4, 4) camera-to-world poses, None where a frame has none.

    Returns (trajectory of the frames with poses, their frame indices), or (None, None) when none has one.
    """
    index = np.array([i for i, pose in enumerate(poses) if pose is not None], dtype=np.int64)
    if len(index) == 0:
        return None, None
    stack = orthonormalize_poses(np.stack([poses[i] for i in index]))
    return Trajectory(np.asarray(timestamps, dtype=np.float64)[index], stack), index


def open_frames(
    colors: Files[Path],
    depths: Files[Path],
    depth_scale: float,
    invalid: tuple[int, ...] = (),
    registered: bool = True,
) -> FrameLoader:
    """The loader of frames ``colors[i]``, ``depths[i]``, sized by the first frame (decoded here).

    registered: colour and depth have one size; otherwise (ScanNet) colour is resized to the depth size.
    Raises what ``probe_first_frame`` raises.
    """
    color_size, depth_size = probe_first_frame(colors[0], depths[0], depth_scale, invalid, registered)
    if registered:
        return FrameLoader(tuple(colors), tuple(depths), depth_scale, color_size, invalid=invalid)
    return FrameLoader(tuple(colors), tuple(depths), depth_scale, depth_size, color_size=color_size, invalid=invalid)


def folder_sequence(
    reader: str,
    folder: Path,
    intrinsics: Intrinsics,
    timestamps: np.ndarray,
    load: FrameLoader,
    ground_truth: GroundTruth = (None, None),
    frame_ids: np.ndarray | None = None,
) -> Sequence:
    """The ``Sequence`` a folder reader returns: named after ``folder``, which is its source.

    timestamps: (N,) seconds. frame_ids: (N,) the recording's frame numbers (default 0..N-1).
    """
    return Sequence(
        name=folder.name,
        format=reader,
        intrinsics=intrinsics,
        timestamps=timestamps,
        load=load,
        ground_truth=ground_truth[0],
        ground_truth_index=ground_truth[1],
        source=str(folder),
        frame_ids=frame_ids,
    )
