"""``results.mcap``: a run's trajectory, mesh and input images as one Foxglove recording.

``export_sequence_mcap`` is the export step's writer (``export.mcap=true``); ``export_run_mcap`` writes the
same file afterwards from a finished run directory (``recon export mcap RUN_DIR``), reopening the sequence
recorded in report.json with the run's config.yaml ``input`` section. Topics and schemas: see
``recon.io.mcap.results``.

The ground truth is drawn in the estimate's world frame (the first keyframe's camera): it is moved by the
inverse of the ATE alignment (SE(3), ``recon.evaluate.ate``); without poses in common it is left out.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from recon.errors import ReconError
from recon.io.mcap.results import FrameImages, MeshInput, write_results_mcap
from recon.stages.prepare import prepare_sequence
from recon.types import Sequence, Trajectory

__all__ = ["MCAP_NAME", "aligned_ground_truth", "export_run_mcap", "export_sequence_mcap"]

logger = logging.getLogger(__name__)

MCAP_NAME = "results.mcap"
DEFAULT_IMAGE_EVERY = 5


def export_sequence_mcap(
    path: Path,
    sequence: Sequence | None,
    trajectory: Trajectory,
    frames: np.ndarray | None,
    mesh: MeshInput | None,
    frame_ids: np.ndarray | None = None,
    image_every: int = DEFAULT_IMAGE_EVERY,
) -> Path:
    """Write ``path`` from the reconstructed ``trajectory`` and the ``sequence`` it came from; returns ``path``.

    frames: (M,) sequence indices of the trajectory's poses (images of every ``image_every``-th one are
    decoded lazily, one at a time); None or no sequence: no images, intrinsics or ground truth.
    frame_ids: (M,) ids of the poses (the MCAP message sequence numbers).
    """
    images: Iterator[FrameImages] | None = None
    ground_truth = intrinsics = None
    if sequence is not None:
        ground_truth = aligned_ground_truth(sequence.ground_truth, trajectory)
        intrinsics = sequence.intrinsics
        if frames is not None:
            images = _decode(sequence, np.asarray(frames, dtype=np.int64)[:: max(int(image_every), 1)])
    return write_results_mcap(
        path,
        estimate=trajectory,
        ground_truth=ground_truth,
        frames=images,
        intrinsics=intrinsics,
        mesh=mesh,
        frame_ids=frame_ids,
        metadata={"sequence": sequence.name if sequence is not None else "", "image_every": str(image_every)},
    )


def export_run_mcap(
    run_dir: str | os.PathLike,
    sequence_path: str | os.PathLike | None = None,
    image_every: int = DEFAULT_IMAGE_EVERY,
) -> Path:
    """Write ``RUN_DIR/results.mcap`` from a finished run directory; returns its path.

    Reads trajectory.tum and mesh.ply, and reopens the input sequence (``sequence_path``, default the
    ``summary.source`` of report.json) with config.yaml's ``input`` section, for the images, intrinsics and
    ground truth; when the recorded sequence is gone the file holds the trajectory and mesh only (a warning).
    Holds the run directory's lock while writing. Raises ReconError when ``run_dir`` is not a finished run,
    RunDirError when a run is using it, InputError when ``sequence_path`` cannot be read.
    """
    from recon.io.formats.json import read_json
    from recon.io.formats.mesh import read_mesh
    from recon.io.formats.trajectory import read_tum
    from recon.rundir import RunDir

    run_dir = Path(run_dir)
    needed = ("trajectory.tum", "mesh.ply", "report.json", "config.yaml")
    if not run_dir.is_dir():
        raise ReconError(f"{run_dir}: no such run directory")
    if not (run_dir / "state.json").is_file():  # checked before locking, which would make a run folder of it
        raise ReconError(f"{run_dir}: not a recon run directory (no state.json); run `recon run` into it first")
    with RunDir(run_dir) as rundir:
        missing = [name for name in needed if not (run_dir / name).is_file()]
        if rundir.stage_entry("export") is None or missing:
            detail = f"missing {', '.join(missing)}" if missing else "its export stage has not finished"
            raise ReconError(f"{run_dir}: not a finished recon run ({detail}); run `recon run` into it first")
        trajectory = read_tum(run_dir / "trajectory.tum")
        vertices, triangles, colors = read_mesh(run_dir / "mesh.ply")
        report = read_json(run_dir / "report.json")
        sequence = _reopen(run_dir, sequence_path, report)
        frames = _frame_indices(sequence, trajectory) if sequence is not None else None
        ids = np.asarray(sequence.frame_ids)[frames] if sequence is not None and frames is not None else None
        return export_sequence_mcap(
            run_dir / MCAP_NAME, sequence, trajectory, frames, (vertices, triangles, colors), ids, image_every
        )


def aligned_ground_truth(ground_truth: Trajectory | None, estimate: Trajectory) -> Trajectory | None:
    """``ground_truth`` moved into the estimate's world frame by the inverse ATE alignment, or None."""
    from recon.evaluate import ate

    if ground_truth is None or len(ground_truth) == 0 or len(estimate) == 0:
        return None
    try:
        alignment = ate(ground_truth, estimate).alignment
    except ValueError as exc:  # no timestamps in common
        logger.warning("ground truth left out of %s: %s", MCAP_NAME, exc)
        return None
    return Trajectory(ground_truth.timestamps, np.linalg.inv(alignment) @ ground_truth.poses)


def _decode(sequence: Sequence, indices: np.ndarray) -> Iterator[FrameImages]:
    """(timestamp, colour, depth) of the given frames, decoded one at a time; unreadable frames are skipped."""
    for i in indices:
        try:
            color, depth = sequence.load(int(i))
        except ReconError as exc:
            logger.warning("frame %d left out of %s: %s", int(i), MCAP_NAME, exc)
            continue
        yield float(sequence.timestamps[i]), color, depth


def _reopen(run_dir: Path, sequence_path: str | os.PathLike | None, report: dict) -> Sequence | None:
    """The run's sequence as the pipeline saw it (``input`` section applied), or None when it is gone."""
    from recon.config import load_config

    config = load_config([run_dir / "config.yaml"])
    if sequence_path is None:
        source = str(report.get("summary", {}).get("source") or "")
        if not source or not Path(source).exists():
            logger.warning(
                "%s: the run's sequence %r is not there (pass its path): %s gets no images or ground truth",
                run_dir,
                source,
                MCAP_NAME,
            )
            return None
        sequence_path = source
    sequence = prepare_sequence(Path(sequence_path), config).sequence
    return sequence


def _frame_indices(sequence: Sequence, trajectory: Trajectory) -> np.ndarray:
    """(M,) sequence indices of the trajectory's timestamps; ReconError when some are not in the sequence."""
    times = np.asarray(sequence.timestamps, dtype=np.float64)
    pos = np.clip(np.searchsorted(times, trajectory.timestamps), 1, max(len(times) - 1, 1))
    lower = pos - 1
    nearest = np.where(
        np.abs(times[lower] - trajectory.timestamps) <= np.abs(times[pos] - trajectory.timestamps), lower, pos
    )
    off = np.abs(times[nearest] - trajectory.timestamps) > 1e-6
    if off.any():
        raise ReconError(
            f"{sequence.source or sequence.name}: {int(off.sum())} of the run's {len(trajectory)} poses have no frame "
            "at their timestamp: is this the sequence the run reconstructed?"
        )
    return nearest.astype(np.int64)
