"""ScanNet scenes as exported by ScanNet's ``SensReader`` (``reader.py --export_*``).

Layout::

    color/N.jpg                    colour (1296x968 in ScanNet), resized to the depth size (cv2.INTER_AREA)
    depth/N.png                    uint16 millimetres, 0 invalid (640x480)
    pose/N.txt                     4x4 camera-to-world; a pose of -inf/nan means "tracking lost": no pose
    intrinsic/intrinsic_depth.txt  4x4, the top-left 3x3 is the depth camera matrix

N are frame numbers (kept as ``Sequence.frame_ids``). Frame N is taken to be at N / fps seconds, 30 Hz
unless the ``fps`` option says otherwise. Intrinsics are the depth camera's, for the depth resolution.

Options: ``intrinsics``, ``depth_scale`` (default 1000), ``fps`` (30).
"""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.io.formats.text import read_matrix, read_pose_file
from recon.io.readers.files import is_folder_with
from recon.io.readers.intrinsics import intrinsics_from_matrix, resolve_intrinsics
from recon.io.readers.loader import folder_sequence, ground_truth_from_poses, open_frames
from recon.io.readers.options import COMMON_OPTIONS, check_options, resolve_depth_scale, resolve_fps
from recon.types import Intrinsics, Sequence

logger = logging.getLogger(__name__)

DEPTH_SCALE = 1000.0
_OPTIONS = (*COMMON_OPTIONS, "fps")
_COLOR_SUFFIXES = (".jpg", ".jpeg", ".png")
_NO_INTRINSICS = "no intrinsic/intrinsic_depth.txt"


class ScanNetReader:
    """``SequenceReader`` for exported ScanNet scenes (color/, depth/, pose/, intrinsic/)."""

    name = "scannet"

    def can_read(self, path: Path) -> bool:
        return is_folder_with(path, folders=("intrinsic", "pose"))

    def open(self, path: Path, **options: Any) -> Sequence:
        """Open an exported ScanNet scene lazily; see the module docstring for the options."""
        check_options(self.name, options, _OPTIONS)
        folder = Path(path)
        scale = resolve_depth_scale(options.get("depth_scale"), DEPTH_SCALE)
        fps = resolve_fps(options.get("fps"))
        numbers, colors, depths = _list_frames(folder)

        load = open_frames(colors, depths, scale, registered=False)
        intrinsics = resolve_intrinsics(
            options.get("intrinsics"), partial(_recorded_intrinsics, folder), load.size, folder, _NO_INTRINSICS
        )
        timestamps = numbers / fps
        pose_files = _numbered(folder / "pose", (".txt",))
        poses = [read_pose_file(pose_files[n]) if n in pose_files else None for n in numbers.tolist()]
        lost = sum(p is None for p in poses)
        if lost:
            logger.info("%s: %d of %d frames have no valid pose", folder, lost, len(poses))
        ground_truth = ground_truth_from_poses(timestamps, poses)
        return folder_sequence(self.name, folder, intrinsics, timestamps, load, ground_truth, numbers)


READER = ScanNetReader()


def _list_frames(folder: Path) -> tuple[np.ndarray, list[Path], list[Path]]:
    """(N,) frame numbers in increasing order with their colour and depth files."""
    colors = _numbered(folder / "color", _COLOR_SUFFIXES)
    depths = _numbered(folder / "depth", (".png",))
    if not depths:
        raise InputError(folder / "depth", "holds no N.png depth images")
    for number in sorted(set(colors) ^ set(depths)):
        if number in depths:
            raise InputError(depths[number], f"frame {number} has no colour image color/{number}.jpg")
        raise InputError(colors[number], f"frame {number} has no depth image depth/{number}.png")
    numbers = np.array(sorted(depths), dtype=np.int64)
    return numbers, [colors[n] for n in numbers], [depths[n] for n in numbers]


def _numbered(folder: Path, suffixes: tuple[str, ...]) -> dict[int, Path]:
    """{N: folder/N.ext} for the files named by a plain frame number."""
    if not folder.is_dir():
        raise InputError(folder, "folder does not exist")
    found: dict[int, Path] = {}
    for file in folder.iterdir():
        if file.stem.isdigit() and file.suffix.lower() in suffixes:
            number = int(file.stem)
            if number in found:
                raise InputError(file, f"frame {number} has two files ({found[number].name}, {file.name})")
            found[number] = file
    return found


def _recorded_intrinsics(folder: Path, depth_size: tuple[int, int]) -> Intrinsics | None:
    """The depth camera matrix (top-left 3x3 of the 4x4 intrinsic/intrinsic_depth.txt)."""
    path = folder / "intrinsic" / "intrinsic_depth.txt"
    if not path.is_file():
        return None
    return intrinsics_from_matrix(read_matrix(path, 4, 4)[:3, :3], depth_size, path)
