"""7-Scenes / SUN3D / 3DMatch frame folders.

Layout, one folder::

    frame-NNNNNN.color.jpg|png   colour
    frame-NNNNNN.depth.png       uint16 millimetres; 0 and 65535 are invalid
    frame-NNNNNN.pose.txt        optional 4x4 camera-to-world pose (rows of 4 numbers; inf/nan = no pose)
    camera-intrinsics.txt        3x3 camera matrix, in the folder or its parent (SUN3D / 3DMatch fragments)

The frame numbers NNNNNN are kept as ``Sequence.frame_ids`` (3DMatch fragments start at e.g. 935).
These folders carry no timestamps: frame NNNNNN is taken to be at NNNNNN / fps seconds, 30 Hz unless the
``fps`` option says otherwise (both Kinect v1 and the Asus Xtion record at 30 Hz).

Options: ``intrinsics``, ``depth_scale`` (default 1000), ``fps`` (30).
"""

from __future__ import annotations

import logging
import re
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.io.formats.text import read_matrix, read_pose_file
from recon.io.readers.intrinsics import intrinsics_from_matrix, resolve_intrinsics
from recon.io.readers.loader import folder_sequence, ground_truth_from_poses, open_frames
from recon.io.readers.options import COMMON_OPTIONS, check_options, resolve_depth_scale, resolve_fps
from recon.types import Intrinsics, Sequence

logger = logging.getLogger(__name__)

DEPTH_SCALE = 1000.0
INVALID_DEPTH = (65535,)
INTRINSICS_FILE = "camera-intrinsics.txt"

_OPTIONS = (*COMMON_OPTIONS, "fps")
_NO_INTRINSICS = f"no {INTRINSICS_FILE} in the folder or its parent"
_FRAME_FILE = re.compile(r"^frame-(\d+)\.(color|depth|pose)\.([A-Za-z]+)$")
_SUFFIXES = {"color": ("jpg", "jpeg", "png"), "depth": ("png",), "pose": ("txt",)}


class FramesReader:
    """``SequenceReader`` for ``frame-NNNNNN.{color,depth,pose}.*`` folders (7-Scenes, SUN3D, 3DMatch)."""

    name = "frames"

    def can_read(self, path: Path) -> bool:
        path = Path(path)
        return path.is_dir() and next(path.glob("frame-*.color.*"), None) is not None

    def open(self, path: Path, **options: Any) -> Sequence:
        """Open a frame folder lazily; see the module docstring for the options."""
        check_options(self.name, options, _OPTIONS)
        folder = Path(path)
        scale = resolve_depth_scale(options.get("depth_scale"), DEPTH_SCALE)
        fps = resolve_fps(options.get("fps"))
        numbers, colors, depths, pose_files = _list_frames(folder)

        load = open_frames(colors, depths, scale, INVALID_DEPTH)
        intrinsics = resolve_intrinsics(
            options.get("intrinsics"), partial(_recorded_intrinsics, folder), load.size, folder, _NO_INTRINSICS
        )
        timestamps = numbers / fps
        poses = [read_pose_file(p) if p is not None else None for p in pose_files]
        with_pose = sum(p is not None for p in poses)
        if 0 < with_pose < len(numbers):
            logger.info("%s: %d of %d frames have no pose", folder, len(numbers) - with_pose, len(numbers))
        ground_truth = ground_truth_from_poses(timestamps, poses)
        return folder_sequence(self.name, folder, intrinsics, timestamps, load, ground_truth, numbers)


READER = FramesReader()


def _list_frames(folder: Path) -> tuple[np.ndarray, list[Path], list[Path], list[Path | None]]:
    """(N,) frame numbers and the colour, depth and (optional) pose file of each, in frame order."""
    found: dict[str, dict[int, Path]] = {"color": {}, "depth": {}, "pose": {}}
    for file in folder.iterdir():
        match = _FRAME_FILE.match(file.name)
        if not match or match.group(3).lower() not in _SUFFIXES[match.group(2)]:
            continue
        number, kind = int(match.group(1)), match.group(2)
        if number in found[kind]:
            raise InputError(file, f"frame {number} has two {kind} files ({found[kind][number].name}, {file.name})")
        found[kind][number] = file
    colors, depths = found["color"], found["depth"]
    if not colors:
        raise InputError(folder, "no frame-NNNNNN.color.{jpg,png} files")
    for number in sorted(set(colors) ^ set(depths)):
        have, lack = (colors, "depth.png") if number in colors else (depths, "color.{jpg,png}")
        stem = have[number].name.split(".")[0]
        raise InputError(have[number], f"frame {number} has no matching {stem}.{lack}")
    numbers = np.array(sorted(colors), dtype=np.int64)
    return (
        numbers,
        [colors[n] for n in numbers],
        [depths[n] for n in numbers],
        [found["pose"].get(int(n)) for n in numbers],
    )


def _recorded_intrinsics(folder: Path, size: tuple[int, int]) -> Intrinsics | None:
    """Intrinsics from camera-intrinsics.txt in ``folder`` or its parent, for images of ``size``."""
    for candidate in (folder / INTRINSICS_FILE, folder.parent / INTRINSICS_FILE):
        if candidate.is_file():
            return intrinsics_from_matrix(read_matrix(candidate, 3, 3), size, candidate)
    return None
