"""Helpers shared by the sequence readers: listing files, intrinsics, options, text tables, atomic writes.

Options every reader accepts (``open_sequence(path, **options)``):

- ``intrinsics``: an ``Intrinsics``, a string ``"fx,fy,cx,cy"``, a mapping ``{fx, fy, cx, cy}`` or a preset name
  (see ``PRESETS``). Passed intrinsics override the recording's own. ``None`` or ``""`` = use the recording's.
- ``depth_scale``: raw depth units per metre (1000 for millimetres, 5000 for TUM); ``0`` or ``None`` = the
  format's own default.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from recon.errors import ConfigError, InputError
from recon.io.atomic import atomic_write_bytes
from recon.io.images import read_color, read_depth
from recon.types import Intrinsics, Trajectory

logger = logging.getLogger(__name__)

COLOR_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".pgm")

INTRINSICS_HINT = "pass --intrinsics fx,fy,cx,cy or --set input.intrinsics=fx,fy,cx,cy (or a preset: {presets})"

_TUM_FR1_DISTORTION = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
_TUM_FR2_DISTORTION = (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)

PRESETS: dict[str, Intrinsics] = {
    "tum-fr1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480, _TUM_FR1_DISTORTION),
    "tum-fr2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480, _TUM_FR2_DISTORTION),
    "tum-fr3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
    "primesense": Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480),
    "icl-nuim": Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480),
    "kinect-v1-7scenes": Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480),
}
"""Published sensor intrinsics, all for 640x480 images (scaled when the images are a same-aspect resize)."""

COMMON_OPTIONS = ("intrinsics", "depth_scale")


# ----------------------------------------------------------------------------------------------- options


def check_options(reader: str, options: Mapping[str, Any], allowed: Iterable[str]) -> None:
    """ConfigError naming the first option ``reader`` does not understand."""
    allowed = tuple(allowed)
    for key in options:
        if key not in allowed:
            raise ConfigError(f"format {reader!r} has no option {key!r} (options: {', '.join(allowed)})")


def resolve_depth_scale(value: float | None, default: float) -> float:
    """Raw depth units per metre: ``value``, or ``default`` when ``value`` is 0/None."""
    if value is None or value == 0:
        return float(default)
    try:
        scale = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"depth_scale={value!r}: expected a number (raw units per metre)") from None
    if not math.isfinite(scale) or scale <= 0:
        raise ConfigError(f"depth_scale={value!r}: must be a positive number of raw units per metre")
    return scale


def resolve_fps(value: float | None, default: float = 30.0) -> float:
    """Frame rate in Hz used to make timestamps for formats without them."""
    if value is None or value == 0:
        return float(default)
    try:
        fps = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"fps={value!r}: expected a number of frames per second") from None
    if not math.isfinite(fps) or fps <= 0:
        raise ConfigError(f"fps={value!r}: must be positive")
    return fps


# -------------------------------------------------------------------------------------------- intrinsics


def parse_intrinsics(value: Any, width: int, height: int) -> Intrinsics:
    """Intrinsics for images of ``width`` x ``height`` pixels from a user value.

    ``value``: an ``Intrinsics`` (its size must match), a preset name from ``PRESETS`` (scaled to the image
    size when that is a same-aspect resize of 640x480), a string ``"fx,fy,cx,cy"`` (commas or spaces), a
    sequence of 4 numbers, or a mapping with ``fx, fy, cx, cy`` (optional ``width``, ``height``,
    ``distortion``). Raises ValueError with a one-line reason.
    """
    if isinstance(value, Intrinsics):
        if (value.width, value.height) != (width, height):
            raise ValueError(f"intrinsics are for {value.width}x{value.height} images, the images are {width}x{height}")
        return value
    if isinstance(value, str):
        text = value.strip()
        key = text.lower().replace("_", "-")
        if key in PRESETS:
            return _preset_for_size(key, width, height)
        parts = [p for p in re.split(r"[,\s]+", text) if p]
        if len(parts) != 4:
            raise ValueError(f"{value!r} is neither 'fx,fy,cx,cy' nor a preset ({', '.join(PRESETS)})")
        return _from_numbers(parts, width, height)
    if isinstance(value, Mapping):
        return _from_mapping(value, width, height)
    if isinstance(value, (list, tuple, np.ndarray)) and len(value) == 4:
        return _from_numbers(list(value), width, height)
    raise ValueError(f"cannot read intrinsics from {value!r}: expected 'fx,fy,cx,cy' or a preset")


def _preset_for_size(key: str, width: int, height: int) -> Intrinsics:
    preset = PRESETS[key]
    if (preset.width, preset.height) == (width, height):
        return preset
    if abs(width * preset.height - height * preset.width) > max(width, height) * 0.01 * preset.height:
        raise ValueError(
            f"preset {key!r} is for {preset.width}x{preset.height} images, not {width}x{height}: pass fx,fy,cx,cy"
        )
    logger.info("scaling preset %s from %dx%d to %dx%d", key, preset.width, preset.height, width, height)
    return preset.scaled(width, height)


def _from_numbers(parts: list[Any], width: int, height: int) -> Intrinsics:
    try:
        fx, fy, cx, cy = (float(p) for p in parts)
    except (TypeError, ValueError):
        raise ValueError(f"intrinsics {parts!r}: expected four numbers fx,fy,cx,cy") from None
    return _checked(Intrinsics(fx, fy, cx, cy, int(width), int(height)))


def _from_mapping(value: Mapping[str, Any], width: int, height: int) -> Intrinsics:
    known = {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
    unknown = sorted(set(map(str, value)) - known)
    if unknown:
        raise ValueError(f"unknown intrinsics key {unknown[0]!r} (expected fx, fy, cx, cy)")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
    if missing:
        raise ValueError(f"intrinsics lack {', '.join(missing)}")
    size = (int(value.get("width", width)), int(value.get("height", height)))
    if size != (width, height):
        raise ValueError(f"intrinsics are for {size[0]}x{size[1]} images, the images are {width}x{height}")
    base = _from_numbers([value["fx"], value["fy"], value["cx"], value["cy"]], width, height)
    distortion = value.get("distortion")
    if distortion:
        try:
            coefficients = tuple(float(d) for d in distortion)
        except (TypeError, ValueError):
            raise ValueError(f"distortion {distortion!r}: expected a list of numbers") from None
        return Intrinsics(base.fx, base.fy, base.cx, base.cy, width, height, coefficients)
    return base


def _checked(intrinsics: Intrinsics) -> Intrinsics:
    values = (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
    if not all(math.isfinite(v) for v in values) or intrinsics.fx <= 0 or intrinsics.fy <= 0:
        raise ValueError(f"intrinsics {values}: fx and fy must be positive and all values finite")
    if not (0 <= intrinsics.cx <= intrinsics.width and 0 <= intrinsics.cy <= intrinsics.height):
        size = (intrinsics.width, intrinsics.height)
        logger.warning("principal point (%g, %g) lies outside the %dx%d image", *values[2:], *size)
    return intrinsics


def resolve_intrinsics(
    option: Any,
    find_recorded: Callable[[], Intrinsics | None],
    size: tuple[int, int],
    path: Path,
    missing: str,
) -> Intrinsics:
    """The intrinsics a sequence uses: the ``intrinsics`` option if given, else the recording's own.

    find_recorded: reads the recording's intrinsics (None when it has none); only called without an option,
    so a passed value also stands in for an unusable camera file. size: (width, height) of the images.
    ``missing`` says what the reader looked for, for the InputError raised (naming ``path``) when neither
    exists. A bad option value is a ConfigError.
    """
    width, height = size
    if option is not None and not (isinstance(option, str) and not option.strip()):
        try:
            return parse_intrinsics(option, width, height)
        except ValueError as exc:
            raise ConfigError(f"intrinsics={option!r}: {exc}") from None
    recorded = find_recorded()
    if recorded is None:
        hint = INTRINSICS_HINT.format(presets=", ".join(PRESETS))
        raise InputError(path, f"no intrinsics: {missing}; {hint}")
    if (recorded.width, recorded.height) != (width, height):
        raise InputError(
            path,
            f"intrinsics are for {recorded.width}x{recorded.height} images but the images are {width}x{height}",
        )
    return _checked(recorded)


def intrinsics_from_matrix(K: np.ndarray, size: tuple[int, int], path: Path) -> Intrinsics:
    """Intrinsics from a (3, 3) camera matrix read from ``path``; InputError if it is not a pinhole matrix."""
    K = np.asarray(K, dtype=np.float64)
    if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 1e-9:
        raise InputError(path, f"not a pinhole camera matrix (last row {K[2].tolist()}, expected [0, 0, 1])")
    try:
        fx, fy, cx, cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        return _checked(Intrinsics(fx, fy, cx, cy, int(size[0]), int(size[1])))
    except ValueError as exc:
        raise InputError(path, str(exc)) from None


# ------------------------------------------------------------------------------------------------- files


def natural_key(name: str) -> tuple[Any, ...]:
    """Sort key that orders embedded numbers by value: ``frame2`` before ``frame10``."""
    return tuple(int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name))


def natural_sorted(paths: Iterable[Path]) -> list[Path]:
    """``paths`` sorted by file name with ``natural_key``."""
    return sorted(paths, key=lambda p: natural_key(p.name))


def list_files(folder: Path, suffixes: Iterable[str]) -> list[Path]:
    """Non-hidden files in ``folder`` whose suffix (case-insensitive) is one of ``suffixes``, natural-sorted."""
    wanted = {s.lower() for s in suffixes}
    found = [p for p in Path(folder).iterdir() if not p.name.startswith(".") and p.suffix.lower() in wanted]
    return natural_sorted(p for p in found if p.is_file())


def first_subfolder(folder: Path, names: Iterable[str]) -> Path | None:
    """The first of ``folder/name`` (in the order of ``names``) that is a directory, or None."""
    for name in names:
        candidate = Path(folder) / name
        if candidate.is_dir():
            return candidate
    return None


def read_rows(path: Path) -> list[tuple[int, list[str]]]:
    """(line number from 1, whitespace-split fields) of every non-blank line not starting with ``#``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "file does not exist") from None
    except UnicodeDecodeError:
        raise InputError(path, "not a text file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror})") from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            rows.append((number, stripped.split()))
    return rows


def parse_floats(path: Path, number: int, fields: list[str]) -> list[float]:
    """Fields of line ``number`` of ``path`` as floats; InputError naming the line otherwise."""
    try:
        return [float(f) for f in fields]
    except ValueError:
        bad = next(f for f in fields if not _is_float(f))
        raise InputError(path, f"line {number}: {bad!r} is not a number") from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_table(path: Path, columns: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """A numeric text table: ((N, columns) float64 values, (N,) line numbers).

    Every data line must have exactly ``columns`` numbers, described by ``what`` in the error message.
    """
    rows = read_rows(path)
    values = np.empty((len(rows), columns))
    lines = np.empty(len(rows), dtype=np.int64)
    for k, (number, fields) in enumerate(rows):
        if len(fields) != columns:
            raise InputError(path, f"line {number} has {len(fields)} columns, expected {columns} ({what})")
        values[k] = parse_floats(path, number, fields)
        lines[k] = number
    return values, lines


def read_matrix(path: Path, rows: int, cols: int) -> np.ndarray:
    """(rows, cols) float64 matrix from a whitespace-separated text file (``#`` comments allowed)."""
    table = read_rows(path)
    if len(table) != rows or any(len(fields) != cols for _, fields in table):
        widths = "/".join(str(n) for n in sorted({len(fields) for _, fields in table}))
        found = f"{len(table)} rows of {widths} numbers" if table else "no numbers"
        raise InputError(path, f"expected a {rows}x{cols} matrix, found {found}")
    return np.array([parse_floats(path, number, fields) for number, fields in table], dtype=np.float64)


def check_monotonic(path: Path, times: np.ndarray, lines: np.ndarray) -> None:
    """InputError naming the first line of ``path`` whose timestamp does not increase."""
    steps = np.diff(times)
    bad = np.flatnonzero(~(steps > 0))
    if len(bad):
        k = int(bad[0]) + 1
        raise InputError(
            path,
            f"line {lines[k]}: timestamp {times[k]:.6f} is not after the previous {times[k - 1]:.6f} "
            "(timestamps must increase)",
        )


# ------------------------------------------------------------------------------------------------ frames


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


def ground_truth_from_poses(
    timestamps: np.ndarray, poses: list[np.ndarray | None]
) -> tuple[Trajectory | None, np.ndarray | None]:
    """Ground truth from per-frame (4, 4) camera-to-world poses, None where a frame has none.

    Returns (trajectory of the frames with poses, their frame indices), or (None, None) when none has one.
    """
    index = np.array([i for i, pose in enumerate(poses) if pose is not None], dtype=np.int64)
    if len(index) == 0:
        return None, None
    stack = np.stack([poses[i] for i in index]).astype(np.float64)
    return Trajectory(np.asarray(timestamps, dtype=np.float64)[index], stack), index


def parse_pose(path: Path, values: list[float]) -> np.ndarray | None:
    """(4, 4) pose from 16 numbers read from ``path``; None when any is inf/nan (a frame without pose)."""
    if len(values) != 16:
        raise InputError(path, f"expected a 4x4 pose (16 numbers), found {len(values)}")
    T = np.array(values, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(T).all():
        return None
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(path, f"last row of the 4x4 pose is {T[3].tolist()}, expected [0, 0, 0, 1]")
    return T


def read_pose_file(path: Path) -> np.ndarray | None:
    """(4, 4) camera-to-world pose from a text file of 16 numbers; None when it holds inf/nan."""
    values: list[float] = []
    for number, fields in read_rows(path):
        values.extend(parse_floats(path, number, fields))  # float() reads ScanNet's "-inf" and "nan"
    return parse_pose(path, values)


# ------------------------------------------------------------------------------------------------ writing


def atomic_write_png(path: Path, image: np.ndarray) -> None:
    """Write a PNG atomically: (H, W, 3) uint8 RGB colour or (H, W) uint8/uint16 single channel."""
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, encoded = cv2.imencode(".png", data)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    atomic_write_bytes(path, encoded.tobytes())


def positive_seconds(options: dict[str, Any], key: str, default: float) -> float:
    """The option ``key`` as a positive number of seconds; ``default`` when absent or empty."""
    value = options.get(key)
    if value is None or value == "":
        return default
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}={value!r}: expected a number of seconds") from None
    if not number > 0:
        raise ConfigError(f"{key}={value!r}: must be positive")
    return number
