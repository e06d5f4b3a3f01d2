"""``recon convert SRC DST``: write any readable sequence as a TUM folder or an MCAP recording.

- ``tum``: a TUM RGB-D folder (``recon.io.readers.tum.write_sequence``: colour PNGs, depth PNGs at 5000 units per
  metre, intrinsics.txt, groundtruth.txt when the sequence has poses). Written into a temporary folder
  beside ``dst`` and renamed into place at the end (``recon.io.formats.atomic.atomic_folder``).
- ``mcap``: an MCAP of ROS 2 messages (``recon.io.mcap.write``: rgb8 colour, 16UC1 millimetre depth,
  CameraInfo, TF poses), written to a temporary file and renamed.

Both stream frame by frame (one decoded frame in memory), so recordings of any length convert.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Literal

import numpy as np

from recon.errors import ConfigError, InputError
from recon.io.formats.atomic import atomic_folder
from recon.types import Sequence

logger = logging.getLogger(__name__)

OutputFormat = Literal["tum", "mcap"]
OUTPUT_FORMATS: tuple[str, ...] = ("tum", "mcap")


def output_format(dst: str | os.PathLike) -> OutputFormat:
    """The format a destination's name asks for: ``mcap`` for ``*.mcap``, else ``tum`` (a folder)."""
    return "mcap" if Path(dst).suffix.lower() == ".mcap" else "tum"


def convert_sequence(sequence: Sequence, dst: str | os.PathLike, fmt: OutputFormat, overwrite: bool = False) -> Path:
    """Write ``sequence`` to ``dst`` in format ``fmt`` (``tum`` folder or ``mcap`` file); returns ``dst``.

    ``dst`` must not exist (an empty folder is fine) unless ``overwrite``; it is never the sequence's own
    source. Raises ConfigError for an unknown format and InputError for an unusable destination.
    """
    dst = Path(dst)
    if fmt not in OUTPUT_FORMATS:
        raise ConfigError(f"unknown output format {fmt!r} (supported: {', '.join(OUTPUT_FORMATS)})")
    _check_destination(sequence, dst, overwrite)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "mcap":
        from recon.io.mcap.write import write_mcap

        if dst.is_dir():  # an empty folder (or overwrite): the file takes its name
            shutil.rmtree(dst)
        return write_mcap(sequence, dst)
    return _write_tum(sequence, dst)


def _check_destination(sequence: Sequence, dst: Path, overwrite: bool) -> None:
    if sequence.source and Path(sequence.source).resolve() == dst.resolve():
        raise InputError(dst, "is the sequence's own source; choose another destination")
    if not dst.exists() or overwrite:
        return
    if dst.is_dir() and not any(dst.iterdir()):
        return
    raise InputError(dst, "already exists; choose a new name or remove it first")


def _write_tum(sequence: Sequence, dst: Path) -> Path:
    """TUM folder written under a temporary name beside ``dst``, then renamed to ``dst``."""
    from recon.io.formats.trajectory import write_tum
    from recon.io.readers.tum import write_sequence

    with atomic_folder(dst) as temp:
        full = sequence.ground_truth is not None and len(sequence.ground_truth) == len(sequence)
        frames = _FrameStream(sequence)
        poses = sequence.ground_truth.poses if full else None
        write_sequence(temp, frames.colors(), frames.depths(), sequence.timestamps, sequence.intrinsics, poses)
        if sequence.has_ground_truth and not full:
            write_tum(temp / "groundtruth.txt", sequence.ground_truth)
            logger.info(
                "%s: %d of %d frames have a pose; the TUM reader interpolates between them",
                dst,
                len(sequence.ground_truth),
                len(sequence),
            )
    return dst


class _FrameStream:
    """Each frame decoded once for ``write_sequence``'s two iterables, which it consumes in lockstep."""

    def __init__(self, sequence: Sequence) -> None:
        self.sequence = sequence
        self._depth: np.ndarray | None = None

    def colors(self) -> Iterator[np.ndarray]:
        for i in range(len(self.sequence)):
            color, self._depth = self.sequence.load(i)
            yield color

    def depths(self) -> Iterator[np.ndarray]:
        for _ in range(len(self.sequence)):
            depth, self._depth = self._depth, None
            if depth is None:
                raise RuntimeError("depth requested before its colour image")
            yield depth
