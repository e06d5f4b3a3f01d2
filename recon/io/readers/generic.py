"""Any colour + depth image folder described by a small ``recon.yaml`` beside the images.

Example ``recon.yaml``::

    color: rgb/*.jpg            # a glob or a folder, relative to recon.yaml
    depth: depth                # a glob or a folder (16-bit PNGs)
    intrinsics: {fx: 525, fy: 525, cx: 319.5, cy: 239.5}   # or "fx,fy,cx,cy" or a preset name
    depth_scale: 1000           # raw depth units per metre (required)
    fps: 30                     # optional, default 30: frame i is at i / fps seconds

Colour and depth files are paired by natural-sorted name; their counts must match. Width and height
come from the first image. Unknown keys are an error. The ``intrinsics`` and ``depth_scale`` options
override the file's values (and stand in for them when the file has none).

Options: ``intrinsics``, ``depth_scale``, ``fps``.
"""

from __future__ import annotations

import glob
import logging
import math
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from recon.errors import InputError
from recon.io.readers.files import COLOR_SUFFIXES, DEPTH_SUFFIXES, list_files, natural_key
from recon.io.readers.intrinsics import parse_intrinsics, resolve_intrinsics
from recon.io.readers.loader import folder_sequence, open_frames
from recon.io.readers.options import COMMON_OPTIONS, check_options, resolve_depth_scale, resolve_fps
from recon.types import Intrinsics, Sequence

logger = logging.getLogger(__name__)

CONFIG_FILE = "recon.yaml"
KEYS = ("color", "depth", "intrinsics", "depth_scale", "fps")
_OPTIONS = (*COMMON_OPTIONS, "fps")


class GenericReader:
    """``SequenceReader`` for folders with a ``recon.yaml`` naming the colour and depth images."""

    name = "generic"

    def can_read(self, path: Path) -> bool:
        path = Path(path)
        return (path.is_dir() and (path / CONFIG_FILE).is_file()) or (path.is_file() and path.name == CONFIG_FILE)

    def open(self, path: Path, **options: Any) -> Sequence:
        """Open the folder described by ``recon.yaml`` lazily; see the module docstring."""
        check_options(self.name, options, _OPTIONS)
        path = Path(path)
        config_path = path if path.is_file() else path / CONFIG_FILE
        folder = config_path.parent
        config = read_config(config_path)

        colors = _images(config_path, folder, config["color"], "color", COLOR_SUFFIXES)
        depths = _images(config_path, folder, config["depth"], "depth", DEPTH_SUFFIXES)
        if len(colors) != len(depths):
            raise InputError(
                config_path,
                f"color matches {len(colors)} images but depth matches {len(depths)} (paired by sorted name)",
            )
        scale = resolve_depth_scale(options.get("depth_scale"), config.get("depth_scale") or 0.0)
        if scale == 0:
            raise InputError(config_path, "no depth_scale (raw depth units per metre, e.g. 1000 for millimetres)")
        fps = resolve_fps(options.get("fps"), config.get("fps") or 30.0)

        load = open_frames(colors, depths, scale)
        intrinsics = resolve_intrinsics(
            options.get("intrinsics"),
            partial(_recorded_intrinsics, config_path, config),
            load.size,
            config_path,
            f"{CONFIG_FILE} has no intrinsics",
        )
        return folder_sequence(self.name, folder, intrinsics, np.arange(len(colors)) / fps, load)


READER = GenericReader()


def read_config(path: Path) -> dict[str, Any]:
    """The checked contents of a ``recon.yaml``; InputError naming an unknown key or a bad value."""
    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid YAML ({exc.__class__.__name__})") from None
    if not isinstance(data, dict):
        raise InputError(path, f"expected a mapping with keys {', '.join(KEYS)}")
    for key in data:
        if key not in KEYS:
            raise InputError(path, f"unknown key {key!r} (known keys: {', '.join(KEYS)})")
    for key in ("color", "depth"):
        if not isinstance(data.get(key), str) or not data[key].strip():
            raise InputError(path, f"{key!r} must be a glob or folder name, relative to {CONFIG_FILE}")
    for key in ("depth_scale", "fps"):
        value = data.get(key)
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0
        ):
            raise InputError(path, f"{key!r} must be a positive number, got {value!r}")
    return data


def _images(config_path: Path, folder: Path, pattern: str, key: str, suffixes: tuple[str, ...]) -> list[Path]:
    """Image files named by a folder or glob, relative to ``folder``, natural-sorted."""
    target = folder / pattern
    if target.is_dir():
        files = list_files(target, suffixes)
    else:
        matches = [Path(p) for p in glob.glob(str(target), recursive=True)]
        files = sorted((p for p in matches if p.is_file()), key=lambda p: natural_key(str(p)))
    if not files:
        raise InputError(config_path, f"{key}: {pattern!r} matches no images")
    return files


def _recorded_intrinsics(config_path: Path, config: dict[str, Any], size: tuple[int, int]) -> Intrinsics | None:
    value = config.get("intrinsics")
    if value is None:
        return None
    try:
        return parse_intrinsics(value, *size)
    except ValueError as exc:
        raise InputError(config_path, f"intrinsics: {exc}") from None
