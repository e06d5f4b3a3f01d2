"""The options of ``open_sequence(path, **options)``: checking their names and reading their values.

Options every reader accepts (``COMMON_OPTIONS``):

- ``intrinsics``: an ``Intrinsics``, a string ``"fx,fy,cx,cy"``, a mapping ``{fx, fy, cx, cy}`` or a preset name
  (see ``recon.io.readers.intrinsics.PRESETS``). Passed intrinsics override the recording's own. ``None`` or
  ``""`` = use the recording's.
- ``depth_scale``: raw depth units per metre (1000 for millimetres, 5000 for TUM); ``0`` or ``None`` = the
  format's own default.

A bad value is a ``ConfigError`` naming the option.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

from recon.errors import ConfigError

COMMON_OPTIONS = ("intrinsics", "depth_scale")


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
    return _positive("depth_scale", value, "a number (raw units per metre)", "a positive number of raw units per metre")


def resolve_fps(value: float | None, default: float = 30.0) -> float:
    """Frame rate in Hz used to make timestamps for formats without them."""
    if value is None or value == 0:
        return float(default)
    return _positive("fps", value, "a number of frames per second", "positive")


def positive_seconds(options: dict[str, Any], key: str, default: float) -> float:
    """The option ``key`` as a positive number of seconds; ``default`` when absent or empty."""
    value = options.get(key)
    if value is None or value == "":
        return default
    # inf is allowed: max_dt=inf pairs every frame, gt_max_gap=inf keeps every gap.
    return _positive(key, value, "a number of seconds", "positive", finite=False)


def _positive(key: str, value: Any, expected: str, positive: str, finite: bool = True) -> float:
    """``value`` as a float > 0 (and finite if ``finite``); else ConfigError "expected ..." / "must be ..."."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}={value!r}: expected {expected}") from None
    if not number > 0 or (finite and not math.isfinite(number)):
        raise ConfigError(f"{key}={value!r}: must be {positive}")
    return number
