"""JSON files with numpy values: ``write_json`` (atomic; numpy scalars and arrays, paths, tuples, sets and
dataclasses converted; non-finite floats become null) and ``read_json``."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from recon.io.formats.atomic import atomic_write_text

__all__ = ["read_json", "to_jsonable", "write_json"]

logger = logging.getLogger(__name__)


def to_jsonable(value: Any) -> Any:
    """``value`` with numpy scalars/arrays, paths, tuples, sets and dataclasses turned into JSON types.

    Non-finite floats (NaN, inf) become None, so the output is standard JSON. Mapping keys become str.
    """
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_jsonable(dataclasses.asdict(value))
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, str | int | bool) or value is None:
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, set | frozenset):
        return [to_jsonable(v) for v in sorted(value, key=repr)]
    if isinstance(value, list | tuple):
        return [to_jsonable(v) for v in value]
    raise TypeError(f"cannot write a {type(value).__name__} as JSON")


def write_json(path: str | os.PathLike, data: Any) -> Path:
    """Write ``data`` (see ``to_jsonable``) as indented UTF-8 JSON to ``path``, atomically. Returns the path."""
    text = json.dumps(to_jsonable(data), indent=2, allow_nan=False, ensure_ascii=False) + "\n"
    atomic_write_text(path, text)
    return Path(path)


def read_json(path: str | os.PathLike) -> Any:
    """The JSON value stored in ``path`` (UTF-8)."""
    return json.loads(Path(path).read_text(encoding="utf-8"))
