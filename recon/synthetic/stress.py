"""Stress versions of real recordings: the camera rolling fast about its optical axis, motion blur, and people
walking through the view.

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

``motion_blurred_sequence`` smears every colour image along the camera's own motion (from the ground truth), as a
shutter open while the camera moves: a fast-moving handheld camera's frames are blurred, the shared recordings'
mostly sharp. Subsampled afterwards, a recording blurred over ``streak_frames=k`` stands for a camera k times as
fast whose shutter is open for a whole frame interval:

    blurred = motion_blurred_sequence(sequence, streak_frames=2.0).select(range(0, len(sequence), 2))

``walkers_sequence`` draws the synthetic room's movers (``recon.synthetic.moving``: people and crates) into a real
recording, each walking across the camera's view, with their own depth wherever they are nearer than the recorded
surface: a static room's recording becomes one with people walking through it, its ground truth still exact.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from recon.geometry import pixel_grid, project, scale_motion
from recon.model.augment import roll_frame, roll_pose
from recon.synthetic.moving import WALKING_SPEED, make_object_shape
from recon.synthetic.scene import SyntheticScene
from recon.types import Frame, Intrinsics, Sequence, Trajectory

__all__ = ["motion_blurred_sequence", "roll_schedule", "rolled_sequence", "walkers_sequence"]

CAMERA_HEIGHT_M = 1.4
"""Where the movers' floor is taken to be: this far below the camera (a handheld camera's height)."""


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


def motion_blurred_sequence(sequence: Sequence, streak_frames: float = 1.0, samples: int = 9) -> Sequence:
    """``sequence`` with each colour image blurred along the camera's motion while its shutter is open.

    The shutter is open while the camera covers ``streak_frames`` times its motion from frame i to frame i + 1
    (to i from i - 1 for the last frame; ground-truth poses, camera-to-world, metres), centred on frame i's pose.
    The blurred image is the mean of ``samples`` views along that motion, each the recorded image warped by the
    flow of its own depth (pixels without depth take the frame's median depth: the flow of a turning camera hardly
    depends on depth). Depth stays as recorded; the ground truth is unchanged. Frames still decode lazily, each
    with its neighbour's pose only, not its images. Raises ValueError without a ground-truth pose for every frame.
    """
    if streak_frames < 0 or samples < 1:
        raise ValueError(f"streak_frames must be >= 0 and samples >= 1, got {streak_frames} and {samples}")
    poses = _frame_poses(sequence, "motion blur")
    load, intrinsics = sequence.load, sequence.intrinsics

    def blurred(i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = load(i)
        if len(poses) < 2 or streak_frames == 0:
            return color, depth
        n = i + 1 if i + 1 < len(poses) else i - 1
        step = np.linalg.inv(poses[i]) @ poses[n]  # T_i_n: the camera's motion over one frame interval
        per_frame = step if n > i else np.linalg.inv(step)
        return _blur_along(color, depth, intrinsics, per_frame, streak_frames, samples), depth

    return replace(sequence, name=f"{sequence.name} (motion blur {streak_frames:g} frames)", load=blurred)


def _frame_poses(sequence: Sequence, stress: str) -> np.ndarray:
    """(N, 4, 4) camera-to-world ground-truth pose of every frame of ``sequence``; ValueError if one is missing."""
    index = sequence.ground_truth_index
    if sequence.ground_truth is None or index is None or set(np.asarray(index).tolist()) < set(range(len(sequence))):
        raise ValueError(f"{sequence.name}: {stress} needs a ground-truth pose for every frame")
    poses = np.empty((len(sequence), 4, 4))
    poses[np.asarray(index)] = sequence.ground_truth.poses
    return poses


def _blur_along(
    color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, T_step: np.ndarray, streak: float, samples: int
) -> np.ndarray:
    """(H, W, 3) uint8 ``color`` averaged over the views of cameras at s * ``T_step`` (the camera-i-to-i+1 motion),
    s evenly in [-streak / 2, streak / 2]; ``depth`` (H, W) metres gives each pixel's flow."""
    height, width = depth.shape
    valid = depth > 0
    fill = float(np.median(depth[valid])) if valid.any() else 2.0
    z = np.where(valid, depth, fill).astype(np.float64).reshape(-1)
    u, v = pixel_grid(width, height)
    k = intrinsics
    points = np.stack([(u.reshape(-1) - k.cx) / k.fx * z, (v.reshape(-1) - k.cy) / k.fy * z, z], axis=1)
    total = np.zeros(color.shape, dtype=np.float32)
    for s in np.linspace(-streak / 2.0, streak / 2.0, samples):
        moved = scale_motion(T_step, float(s))
        seen, _ = project((points - moved[:3, 3]) @ moved[:3, :3], intrinsics)  # R^T (p - t): in the moved camera
        # The moved camera sees at pixel p what the recorded image holds about p - flow(p).
        map_x = (2.0 * u - seen[:, 0].reshape(height, width)).astype(np.float32)
        map_y = (2.0 * v - seen[:, 1].reshape(height, width)).astype(np.float32)
        total += cv2.remap(color, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.clip(np.round(total / samples), 0, 255).astype(np.uint8)


def walkers_sequence(
    sequence: Sequence, count: int = 2, seed: int = 0, depth_share: tuple[float, float] = (0.5, 0.8)
) -> Sequence:
    """``sequence`` with ``count`` movers (even k a person, odd k a crate) walking across the camera's view, drawn
    into colour and depth wherever they are nearer than the recorded surface.

    Mover k crosses the line of sight at frame ``c = n (k + 1) / (count + 1)``: it stands in front of the camera there
    (along its optical axis, levelled) at a drawn share ``depth_share`` of frame c's median depth, so between the
    camera and most of what it sees, on a floor ``CAMERA_HEIGHT_M`` below the camera ("up" the cameras' mean up), and
    walks across the view at a drawn walking speed (``WALKING_SPEED``, metres a second, by the timestamps). Its depth
    is exact (no sensor noise). A pixel without recorded depth is tested against the nearest recorded depth within 15
    pixels (holes at edges are the surface's, not free space). The ground truth (the camera's) is unchanged. Frames
    still decode lazily. Raises ValueError without a ground-truth pose for every frame.
    """
    poses = _frame_poses(sequence, "drawing walkers")
    crossings = [min(len(poses) - 1, int(len(poses) * (k + 1) / (count + 1))) for k in range(count)]
    medians = [_median_depth(sequence.load(c)[1]) for c in crossings]
    timestamps = np.asarray(sequence.timestamps, dtype=np.float64)
    paths = _walker_paths(poses, timestamps, crossings, medians, seed, depth_share)
    load, intrinsics = sequence.load, sequence.intrinsics

    def walked(i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = load(i)
        near = [shape.moved(path[i]) for shape, path in paths if _in_front(poses[i], path[i, :3, 3])]
        if not near:
            return color, depth
        movers = near[0].combined(near[1:])
        mover_color, mover_depth = movers.render(poses[i], intrinsics)
        drawn = (mover_depth > 0) & (mover_depth < _holes_filled(depth))
        color, depth = color.copy(), depth.copy()
        color[drawn], depth[drawn] = mover_color[drawn], mover_depth[drawn]
        return color, depth

    return replace(sequence, name=f"{sequence.name} ({count} walkers)", load=walked)


def _walker_paths(
    poses: np.ndarray,
    timestamps: np.ndarray,
    crossings: list[int],
    median_depths: list[float],
    seed: int,
    depth_share: tuple[float, float],
) -> list[tuple[SyntheticScene, np.ndarray]]:
    """(shape, (N, 4, 4) ``T_world_obj`` per frame) of each mover of ``walkers_sequence``, mover k crossing the view
    at frame ``crossings[k]``, whose median depth is ``median_depths[k]`` metres."""
    n = len(poses)
    up = -poses[:, :3, 1].mean(axis=0)  # the cameras' y axis points down
    up /= np.linalg.norm(up)
    paths = []
    for k, (crossing, median) in enumerate(zip(crossings, median_depths, strict=True)):
        rng = np.random.default_rng([seed, 0x3A1C, k])
        kind = "person" if k % 2 == 0 else "box"
        shape = make_object_shape(kind, rng)
        forward = poses[crossing, :3, 2] - (poses[crossing, :3, 2] @ up) * up
        forward /= max(np.linalg.norm(forward), 1e-9)
        walk = np.cross(up, forward) * (1.0 if rng.random() < 0.5 else -1.0)
        distance = float(rng.uniform(*depth_share)) * median
        centre = poses[crossing, :3, 3] + distance * forward - CAMERA_HEIGHT_M * up
        speed = float(rng.uniform(*WALKING_SPEED[kind]))
        R = np.stack([walk, np.cross(up, walk), up], axis=1)  # the mover faces where it walks, its z up
        path = np.tile(np.eye(4), (n, 1, 1))
        path[:, :3, :3] = R
        path[:, :3, 3] = centre + np.outer(speed * (timestamps - timestamps[crossing]), walk)
        paths.append((shape, path))
    return paths


def _median_depth(depth: np.ndarray) -> float:
    """Median of the valid (positive) depth, metres; 2 m where there is none."""
    valid = depth[depth > 0]
    return float(np.median(valid)) if len(valid) else 2.0


def _holes_filled(depth: np.ndarray, reach_px: int = 15) -> np.ndarray:
    """(H, W) ``depth`` with each pixel without depth given the nearest depth recorded within ``reach_px`` pixels
    (the minimum there); infinity where there is none."""
    known = np.where(depth > 0, depth, np.inf).astype(np.float32)
    nearest = cv2.erode(known, np.ones((2 * reach_px + 1, 2 * reach_px + 1), np.uint8))
    return np.where(depth > 0, depth, nearest)


def _in_front(T_world_cam: np.ndarray, point: np.ndarray, max_m: float = 8.0) -> bool:
    """Whether a mover standing at ``point`` (world, metres) is within ``max_m`` and not behind the camera."""
    local = (point - T_world_cam[:3, 3]) @ T_world_cam[:3, :3]
    return bool(-0.5 < local[2] < max_m)
