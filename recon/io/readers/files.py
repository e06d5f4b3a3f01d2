"""Finding a sequence's files: image suffixes, natural sort order, listing a folder."""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

COLOR_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")
DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".pgm")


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


def is_folder_with(path: Path, files: Iterable[str] = (), folders: Iterable[str] = ()) -> bool:
    """Whether ``path`` is a folder holding every one of ``files`` (as files) and ``folders`` (as folders)."""
    path = Path(path)
    return (
        path.is_dir()
        and all((path / name).is_file() for name in files)
        and all((path / name).is_dir() for name in folders)
    )
