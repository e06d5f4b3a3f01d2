"""Camera intrinsics of a sequence: published presets, parsing what the user passes, the recording's own.

``resolve_intrinsics`` decides which a reader uses: the ``intrinsics`` option when given, else what the
recording holds; it names the file and says how to pass intrinsics when there are none.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import ConfigError, InputError
from recon.types import Intrinsics

logger = logging.getLogger(__name__)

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
    find_recorded: Callable[[tuple[int, int]], Intrinsics | None],
    size: tuple[int, int],
    path: Path,
    missing: str,
) -> Intrinsics:
    """The intrinsics a sequence uses: the ``intrinsics`` option if given, else the recording's own.

    find_recorded: reads the recording's intrinsics for images of ``size`` (None when it has none); only
    called without an option, so a passed value also stands in for an unusable camera file. size: (width,
    height) of the images.
    ``missing`` says what the reader looked for, for the InputError raised (naming ``path``) when neither
    exists. A bad option value is a ConfigError.
    """
    width, height = size
    if option is not None and not (isinstance(option, str) and not option.strip()):
        try:
            return parse_intrinsics(option, width, height)
        except ValueError as exc:
            raise ConfigError(f"intrinsics={option!r}: {exc}") from None
    recorded = find_recorded(size)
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
