"""The prepare stage: the sequence as every later stage reads it, from a path or a ``Sequence``.

``prepare_sequence`` opens the input with the ``input`` config section applied: frame selection
(``input.start/stop/step``), a depth cut-off (``input.depth_max``: farther depth becomes invalid), frames whose
timestamp does not increase dropped (and reported), lens distortion removed (``input.undistort``,
``recon.stages.undistort``), and colour resampled onto the depth pixels (``input.color_registration``, fitted by
``recon.stages.colorreg``). The result is a lazy ``Sequence`` view:
frames decode when a stage loads them. ``sequence_fingerprint`` identifies the prepared input for the run
directory's cache.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from recon.config import Config, InputConfig
from recon.errors import ConfigError, ReconError
from recon.io import open_sequence
from recon.rundir import fingerprint
from recon.stages.colorreg import ColorRegistration, estimate_color_registration, register_color
from recon.stages.undistort import undistort_sequence, undistortion
from recon.types import Sequence

__all__ = ["PreparedSequence", "apply_color_registration", "prepare_sequence", "sequence_fingerprint"]

logger = logging.getLogger(__name__)


@dataclass
class PreparedSequence:
    """The sequence as the stages read it, and what preparing it found.

    failures: report entries (frames dropped for repeated timestamps). color_registration: the fitted
    ``recon.stages.colorreg`` estimate (``as_dict``; given numbers: ``{"given": True, ...}``), or None when off.
    undistortion: the recorded distortion and the pinhole intrinsics the frames were resampled to, or None.
    """

    sequence: Sequence
    failures: list[dict[str, Any]]
    color_registration: dict[str, Any] | None
    undistortion: dict[str, Any] | None = None


def prepare_sequence(source: str | os.PathLike | Sequence, config: Config) -> PreparedSequence:
    """Open ``source`` with the ``input`` section applied and check that it can be reconstructed.

    Applies ``input.start/stop/step`` (frame selection), ``input.depth_max`` (farther depth becomes invalid)
    and ``input.color_registration`` (colour resampled onto the depth pixels). Frames whose timestamp does
    not increase (duplicates) are dropped and reported. Raises ReconError for a sequence with fewer than two
    frames left, ConfigError for a malformed ``input.color_registration``.
    """
    cfg = config.input
    if isinstance(source, Sequence):
        sequence = source
    else:
        options: dict[str, Any] = {}
        if cfg.intrinsics:
            options["intrinsics"] = cfg.intrinsics
        if cfg.depth_scale > 0:
            options["depth_scale"] = cfg.depth_scale
        for key in ("color_topic", "depth_topic", "camera_info_topic"):
            if getattr(cfg, key):
                options[key] = getattr(cfg, key)
        sequence = open_sequence(Path(source), **options)
    name = sequence.source or sequence.name
    stop = len(sequence) if cfg.stop < 0 else min(cfg.stop, len(sequence))
    if (cfg.start, stop, cfg.step) != (0, len(sequence), 1):
        sequence = sequence.select(range(cfg.start, stop, cfg.step))
    if cfg.depth_max > 0:
        sequence = _limit_depth(sequence, cfg.depth_max)
    if len(sequence) == 0:
        raise ReconError(f"{name}: the sequence has no frames")
    sequence, failures = _drop_repeated_timestamps(sequence)
    if len(sequence) < 2:
        raise ReconError(f"{name}: {len(sequence)} frame; a reconstruction needs at least 2 frames")
    resampling = undistortion(sequence.intrinsics) if cfg.undistort else None
    if resampling is not None:
        logger.info("%s: undistorting %s onto a pinhole camera", name, sequence.intrinsics.distortion)
        recorded, sequence = sequence.intrinsics, undistort_sequence(sequence, resampling)
    sequence, record = apply_color_registration(sequence, cfg)
    undistorted = resampling.as_dict(recorded) if resampling is not None else None
    return PreparedSequence(sequence, failures, record, undistorted)


def apply_color_registration(sequence: Sequence, cfg: InputConfig) -> tuple[Sequence, dict[str, Any] | None]:
    """``sequence`` with ``cfg.color_registration`` applied (a view whose frames decode registered colour) and
    the report record (``PreparedSequence.color_registration``). Raises ConfigError for a malformed value."""
    registration, record = _color_registration(sequence, cfg)
    if not registration.is_identity:
        sequence = _register_colors(sequence, registration)
    return sequence, record


def _color_registration(sequence: Sequence, cfg: InputConfig) -> tuple[ColorRegistration, dict[str, Any] | None]:
    """(registration to apply, report record) for ``input.color_registration``."""
    mode = str(cfg.color_registration).strip()
    if mode in ("off", ""):
        return ColorRegistration(), None
    if mode != "auto":
        try:
            registration = ColorRegistration(*(float(v) for v in mode.split(",")))
        except (TypeError, ValueError):
            raise ConfigError(
                f"input.color_registration: {mode!r} is not 'auto', 'off' or 'scale,shift_x,shift_y,baseline_x'"
            ) from None
        return registration, {"given": True, **dataclasses.asdict(registration)}
    count = max(1, min(cfg.color_registration_frames, len(sequence)))
    ids = np.unique(np.linspace(0, len(sequence) - 1, count).round().astype(int))
    samples, used = [], []
    for i in ids:
        try:
            samples.append(sequence.load(int(i)))
            used.append(int(i))
        except ReconError as exc:  # a corrupt frame is the register stage's to report
            logger.warning("colour-to-depth registration: frame %d skipped: %s", i, exc)
    estimate = estimate_color_registration(samples, sequence.intrinsics, frame_ids=used)
    return (estimate.registration if estimate.applied else ColorRegistration()), estimate.as_dict()


def _register_colors(sequence: Sequence, registration: ColorRegistration) -> Sequence:
    load = sequence.load

    def registered(i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = load(i)
        return register_color(color, depth, sequence.intrinsics, registration), depth

    return dataclasses.replace(sequence, load=registered)


def _limit_depth(sequence: Sequence, depth_max: float) -> Sequence:
    load = sequence.load

    def limited(i: int) -> tuple[np.ndarray, np.ndarray]:
        color, depth = load(i)
        return color, np.where(depth <= depth_max, depth, np.float32(0.0)).astype(np.float32)

    return dataclasses.replace(sequence, load=limited)


def _drop_repeated_timestamps(sequence: Sequence) -> tuple[Sequence, list[dict[str, Any]]]:
    """Keep each frame whose timestamp is after the last kept one's; report the others."""
    ts = sequence.timestamps
    keep, dropped = [0], []
    for k in range(1, len(ts)):
        (keep if ts[k] > ts[keep[-1]] else dropped).append(k)
    if not dropped:
        return sequence, []
    ids = np.asarray(sequence.frame_ids)
    logger.warning("%d frame(s) with repeated or decreasing timestamps dropped", len(dropped))
    failure = {
        "kind": "duplicate_timestamp",
        "frames": [int(ids[k]) for k in dropped],
        "reason": f"{len(dropped)} frame(s) whose timestamp is not after the previous frame's were dropped",
    }
    return sequence.select(keep), [failure]


def sequence_fingerprint(sequence: Sequence, input_section: dict[str, Any]) -> str:
    """Hash of what identifies the input: metadata, timestamps, intrinsics, ground truth, the ``input``
    config section and the decoded images of the first, middle and last frames (not every frame: cheap)."""
    n = len(sequence)
    samples: list[Any] = []
    for i in sorted({0, n // 2, n - 1}):
        try:
            samples.append(sequence.load(i))
        except ReconError as exc:
            samples.append(str(exc))
    gt = None
    if sequence.ground_truth is not None:
        gt = (sequence.ground_truth.timestamps, sequence.ground_truth.poses, sequence.ground_truth_index)
    return fingerprint(
        sequence.name,
        sequence.format,
        sequence.source,
        sequence.timestamps,
        np.asarray(sequence.frame_ids),
        sequence.intrinsics.as_dict(),
        gt,
        input_section,
        samples,
    )
