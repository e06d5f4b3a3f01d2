"""Lens undistortion: images whose intrinsics carry distortion become pinhole images, once, as they are decoded.

TUM freiburg1/2 recordings, for one, store their images as the sensor saw them (fr1: k1 0.26, k2 -0.95). Every
later stage assumes a pinhole camera, so the prepare stage resamples each frame onto a pinhole camera whose
matrix keeps every output pixel inside the recorded image (OpenCV's optimal new camera matrix at alpha 0):
colour bilinearly, depth at the nearest pixel (interpolating would invent depth across object edges; a depth
value is the distance along the optical axis, which resampling leaves as it is).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from recon.types import Intrinsics, Sequence

__all__ = ["Undistortion", "undistort_sequence", "undistortion"]


@dataclass(frozen=True)
class Undistortion:
    """The resampling of one camera: pixel maps (H, W) float32 into the recorded image, and the pinhole result."""

    map_x: np.ndarray
    map_y: np.ndarray
    intrinsics: Intrinsics
    """The undistorted images' pinhole intrinsics (no distortion), same size as the recorded ones."""

    def apply(self, color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(colour (H, W, 3) uint8, depth (H, W) float32 metres, 0 invalid) resampled onto the pinhole camera."""
        color = cv2.remap(color, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        depth = cv2.remap(depth, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return color, depth

    def as_dict(self, recorded: Intrinsics) -> dict[str, object]:
        """What was done, for report.json."""
        k = self.intrinsics
        return {"distortion": list(recorded.distortion or ()), "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}


def undistortion(intrinsics: Intrinsics) -> Undistortion | None:
    """The resampling that removes ``intrinsics.distortion`` (OpenCV k1, k2, p1, p2[, k3]); None when there is none."""
    coefficients = np.asarray(intrinsics.distortion or (), dtype=np.float64)
    if not np.any(coefficients):
        return None
    size = (intrinsics.width, intrinsics.height)
    K_new, _ = cv2.getOptimalNewCameraMatrix(intrinsics.K, coefficients, size, 0.0, size)
    map_x, map_y = cv2.initUndistortRectifyMap(intrinsics.K, coefficients, None, K_new, size, cv2.CV_32FC1)
    pinhole = Intrinsics(
        float(K_new[0, 0]), float(K_new[1, 1]), float(K_new[0, 2]), float(K_new[1, 2]), *size, distortion=None
    )
    return Undistortion(map_x, map_y, pinhole)


def undistort_sequence(sequence: Sequence, resampling: Undistortion) -> Sequence:
    """A view of ``sequence`` whose frames decode undistorted, with the pinhole intrinsics."""
    load = sequence.load

    def undistorted(i: int) -> tuple[np.ndarray, np.ndarray]:
        return resampling.apply(*load(i))

    return dataclasses.replace(sequence, load=undistorted, intrinsics=resampling.intrinsics)
