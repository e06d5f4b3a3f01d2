"""TUM RGB-D sequences: ``rgb.txt``, ``depth.txt``, optional ``groundtruth.txt``, depth / 5000.

Layout (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)::

    rgb.txt          timestamp path        (lines starting with # are comments)
    depth.txt        timestamp path
    groundtruth.txt  t tx ty tz qx qy qz qw (camera-to-world, metres, quaternion x y z w)
    intrinsics.txt   fx fy cx cy width height [distortion...]   (optional; written by ``write_sequence``)

Colour and depth are paired by nearest timestamp, one to one, within ``max_dt`` seconds (TUM's own
``associate.py`` rule: closest pairs first). The sequence has one frame per paired colour image, with the
colour timestamp; ``frame_ids`` are the colour images' positions in rgb.txt (from 0). Ground truth is
interpolated (linear / slerp) to the colour times. A frame within ``gt_tolerance`` of a ground-truth sample has
ground truth; any other frame outside the ground-truth span or inside a gap of more than ``gt_max_gap`` seconds
between samples gets none (``recon.io.readers.loader.sampled_at``).

Intrinsics, first found: the ``intrinsics`` option; ``intrinsics.txt``; the Freiburg camera named by the
folder (``rgbd_dataset_freiburgN_*``, ``...-frN-...``) or by rgb.txt's ``# file: '...freiburgN...bag'``
header (the published fr1/fr2/fr3 calibration; images are not undistorted, so fr1/fr2 carry distortion).

Options: ``intrinsics``, ``depth_scale`` (default 5000), ``max_dt`` (0.02 s), ``gt_tolerance`` (0.02 s),
``gt_max_gap`` (0.1 s).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.geometry import interpolate_poses, matrix_to_quaternion, quaternion_to_matrix
from recon.io.formats.atomic import atomic_write_png, atomic_write_text
from recon.io.formats.text import check_monotonic, read_rows, read_table
from recon.io.readers.files import is_folder_with
from recon.io.readers.intrinsics import PRESETS, resolve_intrinsics
from recon.io.readers.loader import GroundTruth, folder_sequence, open_frames, sampled_at
from recon.io.readers.options import COMMON_OPTIONS, check_options, positive_seconds, resolve_depth_scale
from recon.types import Intrinsics, Sequence, Trajectory

logger = logging.getLogger(__name__)

DEPTH_SCALE = 5000.0
"""TUM depth PNGs hold 5000 units per metre."""

_OPTIONS = (*COMMON_OPTIONS, "max_dt", "gt_tolerance", "gt_max_gap")
_NO_INTRINSICS = "no intrinsics.txt, and neither the folder name nor rgb.txt names a freiburg1/2/3 camera"
_CAMERA_IN_NAME = re.compile(r"(?:freiburg|(?<![a-z0-9])fr)([123])(?![0-9])")


@dataclass(frozen=True)
class _ImageList:
    """One of rgb.txt / depth.txt: (N,) timestamps, their files, and the lines they came from."""

    path: Path
    times: np.ndarray
    files: list[Path]
    lines: np.ndarray


class TumReader:
    """``SequenceReader`` for TUM RGB-D folders."""

    name = "tum"

    def can_read(self, path: Path) -> bool:
        return is_folder_with(path, files=("rgb.txt", "depth.txt"))

    def open(self, path: Path, **options: Any) -> Sequence:
        """Open a TUM folder lazily; see the module docstring for the options."""
        check_options(self.name, options, _OPTIONS)
        folder = Path(path)
        max_dt = positive_seconds(options, "max_dt", 0.02)
        scale = resolve_depth_scale(options.get("depth_scale"), DEPTH_SCALE)

        colors = _read_image_list(folder / "rgb.txt")
        depths = _read_image_list(folder / "depth.txt")
        pairs = associate(colors.times, depths.times, max_dt)
        if len(pairs) == 0:
            raise InputError(
                folder / "rgb.txt",
                f"no colour timestamp has a depth timestamp in {folder / 'depth.txt'} within max_dt={max_dt:g} s",
            )
        if len(pairs) < len(colors.times):
            logger.info(
                "%s: %d of %d colour frames have no depth within %g s; dropped",
                folder,
                len(colors.times) - len(pairs),
                len(colors.times),
                max_dt,
            )
        ci, di = pairs[:, 0], pairs[:, 1]
        color_files = tuple(colors.files[k] for k in ci)
        depth_files = tuple(depths.files[k] for k in di)

        load = open_frames(color_files, depth_files, scale)
        intrinsics = resolve_intrinsics(
            options.get("intrinsics"), partial(_recorded_intrinsics, folder), load.size, folder, _NO_INTRINSICS
        )
        timestamps = colors.times[ci]
        ground_truth: GroundTruth = (None, None)
        gt_path = folder / "groundtruth.txt"
        if gt_path.is_file():
            ground_truth = _ground_truth(
                gt_path,
                timestamps,
                positive_seconds(options, "gt_tolerance", 0.02),
                positive_seconds(options, "gt_max_gap", 0.1),
            )
        return folder_sequence(self.name, folder, intrinsics, timestamps, load, ground_truth, ci.astype(np.int64))


READER = TumReader()


# --------------------------------------------------------------------------------------------- reading


def _read_image_list(path: Path) -> _ImageList:
    """Parse rgb.txt / depth.txt; InputError for bad lines, decreasing times or missing files."""
    rows = read_rows(path)
    if not rows:
        raise InputError(path, "lists no images")
    times = np.empty(len(rows))
    lines = np.empty(len(rows), dtype=np.int64)
    files: list[Path] = []
    for k, (number, fields) in enumerate(rows):
        if len(fields) != 2:
            raise InputError(path, f"line {number} has {len(fields)} columns, expected 2 (timestamp path)")
        try:
            times[k] = float(fields[0])
        except ValueError:
            raise InputError(path, f"line {number}: timestamp {fields[0]!r} is not a number") from None
        file = path.parent / fields[1]
        if not file.is_file():
            raise InputError(path, f"line {number}: {fields[1]} does not exist")
        files.append(file)
        lines[k] = number
    check_monotonic(path, times, lines)
    return _ImageList(path, times, files, lines)


def associate(first: np.ndarray, second: np.ndarray, max_dt: float) -> np.ndarray:
    """One-to-one pairs (K, 2) of indices into two increasing timestamp arrays, |dt| <= max_dt.

    Closest pairs are taken first, as TUM's ``associate.py`` does; rows are sorted by the first index.
    """
    candidates = []
    lo = np.searchsorted(second, first - max_dt, side="left")
    hi = np.searchsorted(second, first + max_dt, side="right")
    for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
        for j in range(a, b):
            candidates.append((abs(first[i] - second[j]), i, j))
    candidates.sort()
    used_first, used_second, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def _recorded_intrinsics(folder: Path, size: tuple[int, int]) -> Intrinsics | None:
    """intrinsics.txt if present, else the Freiburg camera named by the folder or rgb.txt."""
    own = folder / "intrinsics.txt"
    if own.is_file():
        intrinsics = read_intrinsics_txt(own)
        if (intrinsics.width, intrinsics.height) != size:
            raise InputError(
                own, f"is for {intrinsics.width}x{intrinsics.height} images, the images are {size[0]}x{size[1]}"
            )
        return intrinsics
    camera = freiburg_camera(folder)
    if camera is None:
        return None
    preset = PRESETS[f"tum-fr{camera}"]
    if (preset.width, preset.height) != size:
        raise InputError(folder, f"freiburg{camera} images are 640x480, these are {size[0]}x{size[1]}")
    return preset


def read_intrinsics_txt(path: Path) -> Intrinsics:
    """``fx fy cx cy width height [distortion...]`` on one line (``#`` comments allowed)."""
    rows = read_rows(path)
    if len(rows) != 1 or len(rows[0][1]) < 6:
        raise InputError(path, "expected one line 'fx fy cx cy width height [distortion...]'")
    number, fields = rows[0]
    try:
        fx, fy, cx, cy = (float(f) for f in fields[:4])
        width, height = int(fields[4]), int(fields[5])
        distortion = tuple(float(f) for f in fields[6:]) or None
    except ValueError:
        raise InputError(path, f"line {number}: expected numbers 'fx fy cx cy width height'") from None
    return Intrinsics(fx, fy, cx, cy, width, height, distortion)


def freiburg_camera(folder: Path) -> int | None:
    """1, 2 or 3 when rgb.txt's ``# file:`` header or else the folder name names a Freiburg camera."""
    from_header = _camera_from_header(folder / "rgb.txt")
    match = _CAMERA_IN_NAME.search(folder.name.lower())
    from_name = int(match.group(1)) if match else None
    if from_header and from_name and from_header != from_name:
        logger.warning(
            "%s: folder name says freiburg%d, rgb.txt says freiburg%d; using rgb.txt", folder, from_name, from_header
        )
    return from_header or from_name


def _camera_from_header(path: Path) -> int | None:
    try:
        with path.open(encoding="utf-8", errors="replace") as stream:
            head = [stream.readline() for _ in range(5)]
    except OSError:
        return None
    for line in head:
        match = re.match(r"#\s*file:\s*'?[^']*freiburg([123])", line.strip())
        if match:
            return int(match.group(1))
    return None


def _ground_truth(path: Path, timestamps: np.ndarray, tolerance: float, max_gap: float) -> GroundTruth:
    """Ground-truth poses interpolated to ``timestamps`` (frames outside the span or in a gap get none)."""
    times, poses = read_groundtruth(path)
    if len(times) == 0:
        return None, None
    index = np.flatnonzero(sampled_at(times, timestamps, tolerance, max_gap))
    if len(index) < len(timestamps):
        logger.info("%s: %d of %d frames have no ground truth", path, len(timestamps) - len(index), len(timestamps))
    if len(index) == 0:
        return None, None
    if len(times) == 1:
        interpolated = np.repeat(poses, len(index), axis=0)
    else:
        interpolated = interpolate_poses(times, poses, timestamps[index])
    return Trajectory(timestamps[index], interpolated), index.astype(np.int64)


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file: ((N,) seconds, (N, 4, 4) camera-to-world poses)."""
    table, lines = read_table(path, 8, "t tx ty tz qx qy qz qw")
    check_monotonic(path, table[:, 0], lines)
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    for k, row in enumerate(table):
        if not np.isfinite(row).all() or np.linalg.norm(row[4:]) < 1e-9:
            raise InputError(path, f"line {lines[k]}: not a valid pose (non-finite value or zero quaternion)")
        poses[k, :3, :3] = quaternion_to_matrix(row[4:])
        poses[k, :3, 3] = row[1:4]
    return table[:, 0], poses


# --------------------------------------------------------------------------------------------- writing


def write_sequence(
    folder: Path,
    colors: Iterable[np.ndarray],
    depths: Iterable[np.ndarray],
    timestamps: np.ndarray,
    intrinsics: Intrinsics,
    poses: np.ndarray | None = None,
) -> None:
    """Write a sequence in TUM layout, every file atomically (temporary name, then ``os.replace``).

    colors: N images (H, W, 3) uint8 RGB; depths: N images (H, W) float32 metres, 0 = invalid (written as
    uint16 at 5000 units per metre; values beyond 13.1 m or non-finite become 0); timestamps: (N,)
    increasing seconds; poses: (N, 4, 4) camera-to-world or None. H, W must match ``intrinsics``.
    Writes ``rgb/<t>.png``, ``depth/<t>.png``, then intrinsics.txt, groundtruth.txt, depth.txt and last
    rgb.txt, so an interrupted write is not taken for a sequence.
    """
    folder = Path(folder)
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    names = [f"{t:.6f}" for t in timestamps]
    _check_timestamps(timestamps, names)
    if poses is not None:
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (len(timestamps), 4, 4) or not np.isfinite(poses).all():
            raise ValueError(f"poses must be a finite ({len(timestamps)}, 4, 4) array, got shape {poses.shape}")
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    size = (intrinsics.height, intrinsics.width)
    for name, color, depth in zip(names, colors, depths, strict=True):  # ValueError on a count mismatch
        atomic_write_png(folder / "rgb" / f"{name}.png", _checked_color(color, size, name))
        atomic_write_png(folder / "depth" / f"{name}.png", _encode_depth(depth, size, name))

    atomic_write_text(folder / "intrinsics.txt", _intrinsics_text(intrinsics))
    if poses is not None:
        atomic_write_text(folder / "groundtruth.txt", _groundtruth_text(names, poses))
    atomic_write_text(folder / "depth.txt", _list_text("depth maps", "depth", names))
    atomic_write_text(folder / "rgb.txt", _list_text("color images", "rgb", names))
    logger.info("wrote %d frames to %s", len(names), folder)


def _check_timestamps(timestamps: np.ndarray, names: list[str]) -> None:
    if len(timestamps) == 0:
        raise ValueError("no frames to write")
    if not np.isfinite(timestamps).all() or np.any(np.diff(timestamps) <= 0):
        raise ValueError("timestamps must be finite and strictly increasing")
    if len(set(names)) != len(names):
        raise ValueError("timestamps closer than 1 microsecond cannot be told apart in TUM file names")


def _checked_color(color: np.ndarray, size: tuple[int, int], name: str) -> np.ndarray:
    color = np.asarray(color)
    if color.shape != (*size, 3) or color.dtype != np.uint8:
        raise ValueError(f"colour {name}: expected ({size[0]}, {size[1]}, 3) uint8, got {color.shape} {color.dtype}")
    return color


def _encode_depth(depth: np.ndarray, size: tuple[int, int], name: str) -> np.ndarray:
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != size:
        raise ValueError(f"depth {name}: expected shape {size}, got {depth.shape}")
    raw = np.round(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * DEPTH_SCALE)
    out_of_range = (raw < 0) | (raw > 65535)
    if out_of_range.any():
        logger.warning("depth %s: %d pixels outside 0-13.1 m written as invalid", name, int(out_of_range.sum()))
        raw[out_of_range] = 0
    return raw.astype(np.uint16)


def _intrinsics_text(intrinsics: Intrinsics) -> str:
    values = [repr(float(v)) for v in (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)]
    values += [str(int(intrinsics.width)), str(int(intrinsics.height))]
    values += [repr(float(d)) for d in intrinsics.distortion or ()]
    return "# fx fy cx cy width height [distortion k1 k2 p1 p2 k3]\n" + " ".join(values) + "\n"


def _groundtruth_text(names: list[str], poses: np.ndarray) -> str:
    lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
    for name, T in zip(names, poses, strict=True):
        t = T[:3, 3]
        q = matrix_to_quaternion(T[:3, :3])
        lines.append(" ".join([name, *(f"{v:.9f}" for v in (*t, *q))]))
    return "\n".join(lines) + "\n"


def _list_text(title: str, folder: str, names: list[str]) -> str:
    lines = [f"# {title}", "# timestamp filename", *(f"{name} {folder}/{name}.png" for name in names)]
    return "\n".join(lines) + "\n"
