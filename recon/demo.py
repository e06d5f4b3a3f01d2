"""The built-in example: a synthetic textured room with exact poses, reconstructed by ``recon run``.

render -> write in TUM layout -> ``run_pipeline`` (reads it back through the reader registry, like any
recording) -> mesh, trajectories, report, and the ATE against the exact poses.
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

from recon.config import Config, load_config
from recon.pipeline import RunResult, StageProgress, run_pipeline
from recon.synthetic import SyntheticConfig, write_synthetic

logger = logging.getLogger(__name__)


@dataclass
class DemoResult:
    sequence_dir: Path
    run: RunResult


def demo_config(overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """The configuration of the demo: the defaults (the train stage measures its budget on the 60 frames and, on a
    CPU, does not train), then ``overrides``."""
    return load_config([], list(overrides))


def run_demo(
    out: Path | None,
    n_frames: int = 60,
    size: tuple[int, int] = (320, 240),
    config: Config | None = None,
    progress: StageProgress | None = None,
) -> DemoResult:
    """Render (or reuse) a synthetic sequence in ``out/sequence`` and reconstruct it into ``out/run``.

    The sequence is rendered once: a rerun into the same ``out`` reads it back (the TUM writer writes
    ``rgb.txt`` last, so a half-written sequence is not taken as complete) and the pipeline's cache
    skips the stages already done.
    """
    out = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="recon-demo-"))
    sequence_dir = out / "sequence"
    if not (sequence_dir / "rgb.txt").is_file():
        logger.info("rendering %d synthetic frames into %s", n_frames, sequence_dir)
        write_synthetic(sequence_dir, SyntheticConfig(n_frames=n_frames, width=size[0], height=size[1]))
    run = run_pipeline(sequence_dir, out / "run", config if config is not None else demo_config(), progress=progress)
    return DemoResult(sequence_dir, run)
