"""The train stage of ``recon run``: adapt the learned model to the sequence itself, without labels.

``adapt_model`` fine-tunes a checkpoint (normally the shipped weights) on the sequence's own frame pairs
with the paper's unsupervised losses (``recon.train.loop.train``, which checkpoints into ``work_dir`` and resumes
from there), and measures what the adaptation changed on a fixed set of evaluation pairs of the same
sequence: the photometric / depth / correspondence losses of the test-time model before and after, and,
where the sequence has ground truth, the pairwise pose error before and after (monitoring only: ground
truth never enters the loss). ``work_dir`` is the one path this stage sees: training is its own IO.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from recon.config import Config, ModelConfig
from recon.geometry import relative_pose
from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.checkpoint import load_checkpoint
from recon.model import MODEL_VERSION, RegistrationModel, model_from_checkpoint
from recon.model.losses import render_losses
from recon.model.network import ARCHITECTURE_FIELDS
from recon.train.loop import ModelInputs, TrainProgress, pose_errors, train
from recon.types import Sequence

__all__ = ["AdaptResult", "adapt_model", "evaluation_pairs", "evaluate_model", "loss_gain"]

logger = logging.getLogger(__name__)


@dataclass
class AdaptResult:
    """What the train stage did.

    model_path: the adapted ``model.pt``. init: the checkpoint it started from (``random-init`` when none).
    before / after: ``evaluate_model`` of the starting and the adapted model on the same ``pairs``
    ((i, j) frame indices): mean losses (``rgb`` L1 on [0, 1], ``depth`` L1 metres, ``corr`` weighted
    residual m^2, ``total``) and, with ground truth, median rotation (degrees) / translation (metres) error.
    adopted: the adapted weights lowered ``total`` by ``train.adopt_min_gain`` (else registration keeps
    ``init``).
    """

    model_path: str
    init: str
    steps: int
    pairs: list[tuple[int, int]] = field(default_factory=list)
    before: dict[str, float] = field(default_factory=dict)
    after: dict[str, float] = field(default_factory=dict)
    final_losses: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0
    adopted: bool = True


def training_model_config(config: ModelConfig, init_checkpoint: Path | None) -> ModelConfig:
    """``config`` with the architecture fields of ``init_checkpoint`` (so its weights always load)."""
    if init_checkpoint is None:
        return config
    stored = load_checkpoint(init_checkpoint, MODEL_VERSION).get("model_config") or {}
    arch = {k: stored[k] for k in ARCHITECTURE_FIELDS if k in stored}
    return ModelConfig(**{**asdict(config), **arch})


def evaluation_pairs(n_frames: int, gap: int, count: int) -> list[tuple[int, int]]:
    """Up to ``count`` pairs (i, i + gap) spread evenly over ``n_frames`` (gap shrinks for short sequences)."""
    gap = max(1, min(gap, n_frames - 1))
    starts = n_frames - gap
    if starts <= 0 or count <= 0:
        return []
    picks = np.unique(np.linspace(0, starts - 1, min(count, starts)).round().astype(int))
    return [(int(i), int(i) + gap) for i in picks]


@torch.no_grad()
def evaluate_model(
    model: RegistrationModel, sequence: Sequence, pairs: list[tuple[int, int]], seed: int = 0
) -> dict[str, float]:
    """Mean test-time losses of ``model`` on ``pairs`` of ``sequence`` and, with ground truth, pose errors.

    The model runs in eval mode with the matching and subsets it registers with; the losses are the training
    losses (``recon.model.losses.render_losses``) of its test-time pose.
    """
    if not pairs:
        return {}
    cfg = model.config
    frames = ModelInputs([sequence], cfg.image_height, cfg.image_width, limit=2 * len(pairs))
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    rot, trans = [], []
    for i, j in pairs:
        batch = frames.batch([(0, i, j)], torch.device("cpu"))
        out = model(*batch, stage="test", generator=torch.Generator().manual_seed(seed))
        for k, v in render_losses(out, *batch, cfg).as_floats().items():
            sums[k] = sums.get(k, 0.0) + v
        gi, gj = sequence.gt_pose(i), sequence.gt_pose(j)
        if gi is not None and gj is not None:
            r, t = pose_errors(out.T_a_b[0].cpu().numpy(), relative_pose(gi, gj))
            rot.append(r)
            trans.append(t)
    model.train(was_training)
    result = {k: v / len(pairs) for k, v in sums.items()}
    if rot:
        result.update(rot_err_deg_median=float(np.median(rot)), trans_err_m_median=float(np.median(trans)))
    return result


def reset_work_dir(work_dir: Path, fingerprint: str, force: bool = False) -> None:
    """Empty ``work_dir`` unless it holds this very training's checkpoints (``fingerprint``, stored beside them).

    ``train`` resumes from the checkpoint it finds: right after a kill, wrong after a configuration change.
    """
    marker = work_dir / "FINGERPRINT"
    if force or not marker.is_file() or marker.read_text().strip() != fingerprint:
        shutil.rmtree(work_dir, ignore_errors=True)
        work_dir.mkdir(parents=True)
        atomic_write_text(marker, fingerprint + "\n")


def adapt_model(
    sequence: Sequence,
    config: Config,
    work_dir: Path,
    init_checkpoint: Path | None,
    progress: Callable[[int, int], None] | None = None,
) -> AdaptResult:
    """Fine-tune ``init_checkpoint`` (None: random init) on ``sequence`` for ``config.train.steps`` steps.

    Writes (and resumes from) ``work_dir/checkpoint.pt``; the adapted weights are ``work_dir/model.pt``.
    Raises ReconError when the sequence is too short for the training pairs. torch's thread count is the
    caller's again afterwards (training sets its own).
    """
    threads = torch.get_num_threads()
    try:
        return _adapt(sequence, config, work_dir, init_checkpoint, progress)
    finally:
        torch.set_num_threads(threads)


def _adapt(
    sequence: Sequence,
    config: Config,
    work_dir: Path,
    init_checkpoint: Path | None,
    progress: Callable[[int, int], None] | None,
) -> AdaptResult:
    start = time.perf_counter()
    mcfg = training_model_config(config.model, init_checkpoint)
    pairs = evaluation_pairs(len(sequence), config.train.frame_gap, config.train.val_pairs)
    before = evaluate_model(_initial_model(mcfg, init_checkpoint, config.train.seed), sequence, pairs, mcfg.seed)

    def report(p: TrainProgress) -> None:
        if progress is not None:
            progress(p.step, p.steps)

    trained = train(
        [sequence], config, work_dir, model_config=mcfg, resume=True, progress=report, init_checkpoint=init_checkpoint
    )
    after_model = model_from_checkpoint(load_checkpoint(trained.model_path, MODEL_VERSION))
    after = evaluate_model(after_model, sequence, pairs, mcfg.seed)
    gain = loss_gain(before, after)
    adopted = gain is None or gain >= config.train.adopt_min_gain
    result = AdaptResult(
        model_path=str(trained.model_path),
        init=str(init_checkpoint) if init_checkpoint is not None else "random-init",
        steps=trained.steps,
        pairs=pairs,
        before=before,
        after=after,
        final_losses=trained.final_losses,
        seconds=time.perf_counter() - start,
        adopted=adopted,
    )
    logger.info("adapted the model for %d steps: %s -> %s", trained.steps, before, after)
    if not adopted:
        logger.info(
            "adapted weights not adopted: the evaluation loss fell by %.1f%% (train.adopt_min_gain %.1f%%)",
            100 * gain,
            100 * config.train.adopt_min_gain,
        )
    return result


def loss_gain(before: dict[str, float], after: dict[str, float]) -> float | None:
    """Fraction by which the mean evaluation loss ``total`` fell from ``before`` to ``after`` (negative: it
    rose), or None without evaluation pairs."""
    if "total" not in before or "total" not in after or before["total"] <= 0:
        return None
    return (before["total"] - after["total"]) / before["total"]


def _initial_model(mcfg: ModelConfig, init_checkpoint: Path | None, seed: int) -> RegistrationModel:
    """The model training starts from: the checkpoint's weights, or the seeded random init ``train`` uses."""
    if init_checkpoint is not None:
        return model_from_checkpoint(load_checkpoint(init_checkpoint, MODEL_VERSION))
    torch.manual_seed(seed)
    return RegistrationModel(mcfg)
