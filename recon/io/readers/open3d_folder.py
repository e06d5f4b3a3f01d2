"""Open3D / Redwood style folders: a colour folder and ``depth/``, paired by sorted file name.

Layout::

    image/ | color/ | rgb/    colour images (first of these that exists)
    depth/                    16-bit depth PNGs, millimetres unless ``depth_scale`` says otherwise
    *.json                    optional Open3D PinholeCameraIntrinsic: width, height, intrinsic_matrix
                              (9 numbers, column-major)
    *.log                     optional Open3D/Redwood trajectory: per frame a line "i j k", then the
                              4 rows of the 4x4 camera-to-world pose; one block per frame, in frame order

Colour and depth files are paired by natural-sorted name; their counts must match. There are no
timestamps: frame i is at i / fps seconds (30 Hz unless the ``fps`` option says otherwise).

Options: ``intrinsics`` (required when the folder has no intrinsics JSON, e.g. ICL-NUIM: ``icl-nuim``),
``depth_scale`` (default 1000), ``fps`` (30), ``trajectory`` (a .log file; default: the folder's only *.log).
"""

from __future__ import annotations

import json
import logging
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.io.formats.text import parse_floats, parse_pose, read_rows
from recon.io.readers.files import (
    COLOR_SUFFIXES,
    DEPTH_SUFFIXES,
    first_subfolder,
    is_folder_with,
    list_files,
    natural_sorted,
)
from recon.io.readers.intrinsics import intrinsics_from_matrix, resolve_intrinsics
from recon.io.readers.loader import GroundTruth, folder_sequence, ground_truth_from_poses, open_frames
from recon.io.readers.options import COMMON_OPTIONS, check_options, resolve_depth_scale, resolve_fps
from recon.types import Intrinsics, Sequence

logger = logging.getLogger(__name__)

DEPTH_SCALE = 1000.0
COLOR_FOLDERS = ("image", "color", "rgb")

_OPTIONS = (*COMMON_OPTIONS, "fps", "trajectory")
_NO_INTRINSICS = "no *.json with an intrinsic_matrix in the folder"


class Open3dFolderReader:
    """``SequenceReader`` for Open3D / Redwood colour + depth folders."""

    name = "open3d"

    def can_read(self, path: Path) -> bool:
        return is_folder_with(path, folders=("depth",)) and first_subfolder(Path(path), COLOR_FOLDERS) is not None

    def open(self, path: Path, **options: Any) -> Sequence:
        """Open an Open3D-style folder lazily; see the module docstring for the options."""
        check_options(self.name, options, _OPTIONS)
        folder = Path(path)
        scale = resolve_depth_scale(options.get("depth_scale"), DEPTH_SCALE)
        fps = resolve_fps(options.get("fps"))
        colors, depths = _list_pairs(folder)

        load = open_frames(colors, depths, scale)
        intrinsics = resolve_intrinsics(
            options.get("intrinsics"), partial(_recorded_intrinsics, folder), load.size, folder, _NO_INTRINSICS
        )
        timestamps = np.arange(len(colors)) / fps
        ground_truth: GroundTruth = (None, None)
        log = _trajectory_file(folder, options.get("trajectory"))
        if log is not None:
            poses = read_log_trajectory(log)
            if len(poses) != len(colors):
                raise InputError(log, f"has {len(poses)} poses for {len(colors)} frames")
            ground_truth = ground_truth_from_poses(timestamps, poses)
        return folder_sequence(self.name, folder, intrinsics, timestamps, load, ground_truth)


READER = Open3dFolderReader()


def _list_pairs(folder: Path) -> tuple[list[Path], list[Path]]:
    """Colour and depth files, natural-sorted by name; InputError when the counts differ or are 0."""
    color_folder = first_subfolder(folder, COLOR_FOLDERS)
    depth_folder = folder / "depth"
    if color_folder is None or not depth_folder.is_dir():
        raise InputError(folder, f"expected a depth/ folder and one of {', '.join(f + '/' for f in COLOR_FOLDERS)}")
    colors = list_files(color_folder, COLOR_SUFFIXES)
    depths = list_files(depth_folder, DEPTH_SUFFIXES)
    if not colors:
        raise InputError(color_folder, "holds no colour images")
    if len(colors) != len(depths):
        raise InputError(
            folder,
            f"{len(colors)} colour images in {color_folder.name}/ but {len(depths)} depth images in depth/ "
            "(frames are paired by sorted file name)",
        )
    return colors, depths


def _recorded_intrinsics(folder: Path, size: tuple[int, int]) -> Intrinsics | None:
    """Intrinsics from the folder's Open3D intrinsics JSON files (all of them must agree)."""
    found: list[tuple[Path, Intrinsics]] = []
    for file in natural_sorted(folder.glob("*.json")):
        intrinsics = read_open3d_intrinsics(file)
        if intrinsics is not None:
            found.append((file, intrinsics))
    if not found:
        return None
    first_file, first = found[0]
    for file, other in found[1:]:
        if other != first:
            raise InputError(file, f"disagrees with {first_file.name} about the intrinsics; pass intrinsics=")
    if (first.width, first.height) != size:
        raise InputError(first_file, f"is for {first.width}x{first.height} images, the images are {size[0]}x{size[1]}")
    return first


def read_open3d_intrinsics(path: Path) -> Intrinsics | None:
    """An Open3D PinholeCameraIntrinsic JSON (width, height, column-major intrinsic_matrix).

    Returns None for a JSON file without ``intrinsic_matrix`` (some other file); InputError when it is
    malformed.
    """
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"not valid JSON ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or "intrinsic_matrix" not in data:
        return None
    matrix = data["intrinsic_matrix"]
    try:
        K = np.array(matrix, dtype=np.float64).reshape(3, 3).T  # column-major
        width, height = int(data["width"]), int(data["height"])
    except (KeyError, TypeError, ValueError):
        raise InputError(path, "expected width, height and a 9-number intrinsic_matrix") from None
    return intrinsics_from_matrix(K, (width, height), path)


def _trajectory_file(folder: Path, option: Any) -> Path | None:
    if option:
        path = Path(option)
        if not path.is_file():
            raise InputError(path, "trajectory file does not exist")
        return path
    logs = natural_sorted(folder.glob("*.log"))
    if len(logs) > 1:
        logger.warning(
            "%s: several .log files (%s); reading none, pass trajectory=", folder, ", ".join(p.name for p in logs)
        )
        return None
    return logs[0] if logs else None


def read_log_trajectory(path: Path) -> list[np.ndarray | None]:
    """Poses of an Open3D/Redwood .log file: per block a metadata line "i j k" and 4 rows of 4 numbers.

    Returns one (4, 4) camera-to-world pose per block, in file order (None where it holds inf/nan).
    """
    rows = read_rows(path)
    if len(rows) % 5:
        raise InputError(path, f"has {len(rows)} lines, expected blocks of 5 (a line 'i j k', then 4 rows of 4)")
    poses: list[np.ndarray | None] = []
    for start in range(0, len(rows), 5):
        number, meta = rows[start]
        if len(meta) != 3:
            raise InputError(path, f"line {number} has {len(meta)} columns, expected 3 (metadata 'i j k')")
        values: list[float] = []
        for number, fields in rows[start + 1 : start + 5]:
            if len(fields) != 4:
                raise InputError(path, f"line {number} has {len(fields)} columns, expected 4 (a pose row)")
            values.extend(parse_floats(path, number, fields))
        poses.append(parse_pose(path, values))
    return poses
