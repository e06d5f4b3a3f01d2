"""Camera poses from the transforms of an MCAP recording (ROS 2 TF, Foxglove FrameTransform).

A transform (parent, child) is ``T_parent_child``: it maps points from frame ``child`` into ``parent``
(its translation is the child's origin in the parent). The pose of ``pose_frame`` in ``world_frame`` is
the product along the chain of parents, ``T_world_cam = T_world_a @ T_a_b @ ... @ T_x_cam``, each link
interpolated to the frame times (linear in translation, slerp in rotation). Static links (``/tf_static``,
or links with a single sample) hold at all times.
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np

from recon.errors import InputError
from recon.geometry import interpolate_poses, make_pose, quaternion_to_matrix
from recon.io.mcap.messages import seconds
from recon.io.readers.loader import sampled_at

logger = logging.getLogger(__name__)


def chain(
    frames: list[str], parents: np.ndarray, children: np.ndarray, pose_frame: str, world_frame: str, path: Path
) -> list[tuple[int, int]]:
    """Links (parent, child) as frame indices from ``pose_frame`` up to ``world_frame`` (or the root when
    ``world_frame`` is empty), the camera's link first. InputError when either frame is missing."""
    if pose_frame not in frames:
        raise InputError(
            path,
            f"pose_frame {pose_frame!r} is not in the recording's transforms (frames: "
            f"{', '.join(sorted(frames)) or 'none'})",
        )
    if world_frame and world_frame not in frames:
        raise InputError(
            path,
            f"world_frame {world_frame!r} is not in the recording's transforms (frames: {', '.join(sorted(frames))})",
        )
    parent_of = _parents(frames, parents, children)
    links: list[tuple[int, int]] = []
    node, seen = frames.index(pose_frame), set()
    target = frames.index(world_frame) if world_frame else -1
    while node != target and node in parent_of and node not in seen:
        seen.add(node)
        links.append((parent_of[node], node))
        node = parent_of[node]
    if world_frame and node != target:
        walked = " <- ".join([frames[node], *(frames[c] for _, c in reversed(links))])
        raise InputError(path, f"no chain of transforms from {world_frame!r} to {pose_frame!r} (found {walked})")
    if not links:
        raise InputError(path, f"pose_frame {pose_frame!r} has no parent frame in the recording's transforms")
    return links


def _parents(frames: list[str], parents: np.ndarray, children: np.ndarray) -> dict[int, int]:
    """Each child's parent (the most frequent one when a child was published under several)."""
    counts: dict[int, Counter[int]] = {}
    for parent, child in zip(parents.tolist(), children.tolist(), strict=True):
        counts.setdefault(child, Counter())[parent] += 1
    out = {}
    for child, seen in counts.items():
        out[child] = seen.most_common(1)[0][0]
        if len(seen) > 1:
            logger.warning(
                "frame %s has several parents (%s); using %s",
                frames[child],
                ", ".join(frames[p] for p in seen),
                frames[out[child]],
            )
    return out


def camera_poses(
    transforms: dict[str, np.ndarray],
    frames: list[str],
    timestamps: np.ndarray,
    pose_frame: str,
    world_frame: str,
    tolerance: float,
    max_gap: float,
    path: Path,
) -> tuple[np.ndarray, np.ndarray]:
    """((N, 4, 4) ``T_world_cam`` at ``timestamps`` (N,) seconds, (N,) bool: the frame has a pose).

    A frame has no pose when a moving link has no sample within ``tolerance`` s of it at either end of
    the link's span, or the frame falls into a gap of more than ``max_gap`` s between samples.
    """
    links = chain(frames, transforms["parent"], transforms["child"], pose_frame, world_frame, path)
    logger.info("ground truth: pose of %s in %s", pose_frame, frames[links[-1][0]])
    poses = np.tile(np.eye(4), (len(timestamps), 1, 1))
    valid = np.ones(len(timestamps), dtype=bool)
    for parent, child in reversed(links):  # from the world down to the camera
        link, ok = _link_poses(transforms, parent, child, timestamps, tolerance, max_gap)
        poses = poses @ link
        valid &= ok
    return poses, valid


def _link_poses(
    transforms: dict[str, np.ndarray],
    parent: int,
    child: int,
    timestamps: np.ndarray,
    tolerance: float,
    max_gap: float,
) -> tuple[np.ndarray, np.ndarray]:
    """One link's (N, 4, 4) ``T_parent_child`` at ``timestamps`` and (N,) validity."""
    rows = np.flatnonzero((transforms["parent"] == parent) & (transforms["child"] == child))
    stamps = transforms["stamp"][rows]
    rows = rows[np.argsort(stamps, kind="stable")]
    times = seconds(transforms["stamp"][rows])
    keep = np.concatenate([[True], np.diff(times) > 0])
    rows, times = rows[keep], times[keep]
    samples = np.stack(
        [
            make_pose(quaternion_to_matrix(q), t)
            for t, q in zip(transforms["translation"][rows], transforms["rotation"][rows], strict=True)
        ]
    )
    if len(rows) == 1 or transforms["static"][rows].all():
        return np.repeat(samples[-1:], len(timestamps), axis=0), np.ones(len(timestamps), dtype=bool)
    return interpolate_poses(times, samples, timestamps), sampled_at(times, timestamps, tolerance, max_gap)
