"""Stress versions of real recordings: the camera rolling fast about its optical axis.

The shared recordings are handheld video held nearly upright; the recordings ``recon`` is judged on include fast
roll. ``rolled_sequence`` turns every frame of a real sequence by its own angle about the principal point
(``recon.model.augment.roll_frame``: an exact camera roll, so the ground truth stays exact once composed with it),
and ``roll_schedule`` gives those angles as a swing of the camera, so consecutive frames differ by up to a few
degrees and frames a second apart by tens of degrees:

    rolled = rolled_sequence(sequence, roll_schedule(len(sequence)))
    recon.io.convert.convert_sequence(rolled, "rolled-kitchen", "tum")

A rolled frame's corners fall outside the recorded image: they are black with no depth (as where a sensor sees
nothing). Colour must already be registered to depth (``recon.stages.prepare.apply_color_registration``) where the
recording needs it: a raw Kinect frame's colour-to-depth offset is fixed in the image, and rolling the images
after the fact would turn it with every frame, which no real camera does.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from recon.model.augment import roll_frame, roll_pose
from recon.types import Frame, Sequence, Trajectory

__all__ = ["roll_schedule", "rolled_sequence"]


def roll_schedule(n_frames: int, amplitude_deg: float = 60.0, period_frames: float = 120.0) -> np.ndarray:
    """(n_frames,) roll angles in degrees: ``amplitude_deg * sin(2 pi i / period_frames)``, a camera swinging
    between -amplitude and +amplitude. The defaults turn it by up to 3.1 degrees a frame (94 deg/s at 30 fps) and
    by 40-60 degrees over 20 frames near the middle of a swing, about the roll of a fast handheld recording."""
    if period_frames <= 0:
        raise ValueError(f"period_frames must be positive, got {period_frames}")
    return amplitude_deg * np.sin(2.0 * np.pi * np.arange(n_frames) / period_frames)


def rolled_sequence(sequence: Sequence, angles_deg: np.ndarray) -> Sequence:
    """``sequence`` with frame i rolled by ``angles_deg[i]`` degrees (counter-clockwise in the image) about the
    principal point: colour bilinear, depth nearest, 0 outside the recorded image. Its ground truth (camera-to-world,
    metres) becomes ``T_world_cam @ roll_pose(angle)``. Frames still decode lazily, one at a time."""
    angles = np.asarray(angles_deg, dtype=np.float64).reshape(-1)
    if len(angles) != len(sequence):
        raise ValueError(f"{len(angles)} roll angles for a sequence of {len(sequence)} frames")
    load, intrinsics = sequence.load, sequence.intrinsics

    def rolled(i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = load(i)
        frame = roll_frame(Frame(i, 0.0, color, depth, intrinsics), float(angles[i]))
        return frame.color, frame.depth

    ground_truth = sequence.ground_truth
    if ground_truth is not None and sequence.ground_truth_index is not None and len(ground_truth):
        turns = np.stack([roll_pose(float(a)) for a in angles[sequence.ground_truth_index]])
        ground_truth = Trajectory(ground_truth.timestamps, ground_truth.poses @ turns)
    return replace(sequence, name=f"{sequence.name} (rolled)", load=rolled, ground_truth=ground_truth)
