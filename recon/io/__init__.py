"""Reading and writing recon's files: sequence readers, file formats, the MCAP recordings, ``recon convert``.

- ``readers/``: one module per RGB-D folder layout (tum, frames, scannet, open3d_folder, generic), each
  exposing ``READER``, plus what they share (options, intrinsics, files, images, the lazy frame loader);
- ``mcap/``: MCAP recordings: the reader, its index and index cache, message decoding, transforms, and
  the two MCAP writers (a sequence; a run's results);
- ``formats/``: files recon reads and writes whole: trajectories and pose graphs, meshes, checkpoints,
  numeric text tables, and the atomic writes every writer goes through;
- ``convert.py``: ``recon convert``.

Sequence formats live behind ``SequenceReader``. ``FORMATS`` is the explicit registry;
``open_sequence`` asks each reader ``can_read(path)`` in registry order (most specific first) unless the
caller names a format.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

from recon.errors import InputError
from recon.types import Sequence


class SequenceReader(Protocol):
    """One input format. ``name`` is what ``recon info`` reports as ``format``."""

    name: str

    def can_read(self, path: Path) -> bool:
        """Cheap check (file names, headers) whether this reader understands ``path``."""
        ...

    def open(self, path: Path, **options: Any) -> Sequence:
        """Open ``path`` lazily; raise InputError naming the file for anything wrong."""
        ...


FORMATS: dict[str, SequenceReader] = {}


def register(reader: SequenceReader) -> SequenceReader:
    FORMATS[reader.name] = reader
    return reader


def detect_format(path: Path) -> SequenceReader:
    """The first registered reader that can read ``path``; InputError when none can."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_dir() and not any(path.iterdir()):
        raise InputError(path, "folder is empty")
    for reader in FORMATS.values():
        if reader.can_read(path):
            return reader
    raise InputError(path, f"no known RGB-D layout (supported: {', '.join(FORMATS)})")


def open_sequence(path: str | Path, format: str | None = None, **options: Any) -> Sequence:
    """Open an RGB-D sequence in any registered format.

    options: ``intrinsics`` (an ``Intrinsics``, ``"fx,fy,cx,cy"`` or a preset name), ``depth_scale``
    (raw units per metre), and per-format options. Raises InputError on bad input.
    """
    path = Path(path)
    if format is not None:
        if format not in FORMATS:
            raise InputError(path, f"unknown format {format!r} (supported: {', '.join(FORMATS)})")
        reader = FORMATS[format]
        if not path.exists():
            raise InputError(path, "no such file or folder")
    else:
        reader = detect_format(path)
    return reader.open(path, **options)


def _register_builtin() -> None:
    # Imported here, after FORMATS exists, because importing any reader module first runs this package.
    # The MCAP reader imports the mcap packages only when an MCAP is opened.
    from recon.io.mcap import reader as mcap
    from recon.io.readers import frames, generic, open3d_folder, scannet, tum

    for module in (generic, scannet, tum, frames, open3d_folder, mcap):
        register(module.READER)


_register_builtin()
