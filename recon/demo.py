"""The built-in example: a synthetic textured room, registered frame to frame, scored against its exact poses.

Until ``recon run`` exists this is the main job end to end: render -> write in TUM layout -> read back
through the reader registry -> chain pairwise registrations -> ATE -> trajectory file.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from recon.evaluate import ate
from recon.io import open_sequence
from recon.io.trajectory import write_trajectory
from recon.pairwise import make_method
from recon.register import chain_consecutive
from recon.synthetic import SyntheticConfig, write_synthetic

logger = logging.getLogger(__name__)

DEFAULT_METHOD = "learned"


@dataclass
class DemoResult:
    sequence_dir: Path
    trajectory_path: Path
    ate_rmse_m: float
    frames: int
    method: str
    bridged: int


def run_demo(
    out: Path | None,
    n_frames: int = 60,
    method: str | None = None,
    size: tuple[int, int] = (320, 240),
    progress: Callable[[int, int], None] | None = None,
) -> DemoResult:
    """Render (or reuse) a synthetic sequence under ``out``, register it and score it.

    The sequence is rendered once: a rerun into the same ``out`` reads it back (the TUM writer writes
    ``rgb.txt`` last, so a half-written sequence is not taken as complete).
    """
    out = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="recon-demo-"))
    sequence_dir = out / "sequence"
    if not (sequence_dir / "rgb.txt").is_file():
        logger.info("rendering %d synthetic frames into %s", n_frames, sequence_dir)
        write_synthetic(sequence_dir, SyntheticConfig(n_frames=n_frames, width=size[0], height=size[1]))
    sequence = open_sequence(sequence_dir)
    name = method or DEFAULT_METHOD
    chain = chain_consecutive(sequence, make_method(name), progress=progress)
    trajectory_path = out / "trajectory.tum"
    write_trajectory(trajectory_path, chain.trajectory)
    assert sequence.ground_truth is not None  # the synthetic writer always writes ground truth
    score = ate(sequence.ground_truth, chain.trajectory)
    return DemoResult(sequence_dir, trajectory_path, score.rmse, len(sequence), name, len(chain.bridged))
