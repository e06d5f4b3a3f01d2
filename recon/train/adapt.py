"""The train stage of ``recon run``: adapt the learned model to the sequence itself, without labels.

``adapt_model`` fine-tunes a checkpoint (normally the shipped weights) on the sequence's own frame pairs
with the paper's unsupervised losses (``recon.train.loop.train``, which checkpoints into ``work_dir`` and resumes
from there), within a time budget measured on the sequence (``recon.train.budget``: a fraction of a lower bound of
the other stages' time; no training at all when it buys fewer than ``train.min_steps`` steps), on pairs at a gap
where the sequence's frames overlap (``overlapping_gap``). It measures what the adaptation changed on evaluation
pairs of the same sequence that training never sees (held back): the photometric / depth / correspondence losses
of the test-time model before and after, the register stage's geometric check pass rate, and, where the sequence
has ground truth, the pairwise pose error (monitoring only: ground truth never enters the loss or the decision).
The adapted weights are adopted only when the loss fell and the pass rate did not (``adoption_problem``).
``work_dir`` is the one path this stage sees: training is its own IO.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from recon.check import GeometricCheck
from recon.config import Config, ModelConfig, TrainConfig
from recon.geometry import relative_pose
from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.checkpoint import load_checkpoint
from recon.model import MODEL_VERSION, RegistrationModel, model_from_checkpoint
from recon.model.losses import render_losses
from recon.model.network import ARCHITECTURE_FIELDS
from recon.train.budget import candidate_gaps, frame_floor_seconds, seconds_per_step
from recon.train.loop import ModelInputs, TrainProgress, pose_errors, train
from recon.types import Frame, Intrinsics, Sequence

__all__ = ["AdaptResult", "adapt_model", "evaluation_pairs", "evaluate_model", "loss_gain"]

logger = logging.getLogger(__name__)

_GAP_PROBES = 6
"""Sample pairs per gap tried by ``overlapping_gap``."""


@dataclass
class AdaptResult:
    """What the train stage did.

    model_path: the adapted ``model.pt``. init: the checkpoint it started from (``random-init`` when none).
    before / after: ``evaluate_model`` of the starting and the adapted model on the same ``pairs``
    ((i, j) frame indices): mean losses (``rgb`` L1 on [0, 1], ``depth`` L1 metres, ``corr`` weighted
    residual m^2, ``total``) and, with ground truth, median rotation (degrees) / translation (metres) error.
    ``before`` / ``after`` also hold ``check_pass_rate`` (``evaluate_model``). adopted: at least
    ``train.min_steps`` steps fitted the budget and the adapted weights lowered ``total`` by
    ``train.adopt_min_gain`` without lowering ``check_pass_rate`` (else registration keeps ``init``); reason: why
    not ('' when adopted). model_path is '' (steps 0) when the budget did not allow training. frame_gap: the
    measured gap of the training and evaluation pairs; gap_pass_rates: the check pass rate at each gap tried.
    budget_seconds: the stage's time budget (None without one).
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
    reason: str = ""
    frame_gap: int = 0
    gap_pass_rates: dict[str, float] = field(default_factory=dict)
    budget_seconds: float | None = None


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
    model: RegistrationModel,
    sequence: Sequence,
    pairs: list[tuple[int, int]],
    seed: int = 0,
    check: GeometricCheck | None = None,
    inputs: ModelInputs | None = None,
) -> dict[str, float]:
    """Mean test-time losses of ``model`` on ``pairs`` of ``sequence`` and, with ground truth, pose errors.

    The model runs in eval mode with the matching and subsets it registers with; the losses are the training
    losses (``recon.model.losses.render_losses``) of its test-time pose. With ``check`` (the register stage's
    geometric check) also ``check_pass_rate``: the fraction of pairs whose pose passes it, judged on the model's
    inputs. inputs: the frames resized for the model (made here when None).
    """
    if not pairs:
        return {}
    cfg = model.config
    frames = inputs or ModelInputs([sequence], cfg.image_height, cfg.image_width, limit=2 * len(pairs))
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    rot, trans, passed = [], [], []
    for i, j in pairs:
        batch = frames.batch([(0, i, j)], torch.device("cpu"))
        out = model(*batch, stage="test", generator=torch.Generator().manual_seed(seed))
        for k, v in render_losses(out, *batch, cfg).as_floats().items():
            sums[k] = sums.get(k, 0.0) + v
        if check is not None:
            T_i_j = out.T_a_b[0].double().cpu().numpy()
            passed.append(not check(_model_frame(frames, sequence, i), _model_frame(frames, sequence, j), T_i_j)[1])
        gi, gj = sequence.gt_pose(i), sequence.gt_pose(j)
        if gi is not None and gj is not None:
            r, t = pose_errors(out.T_a_b[0].cpu().numpy(), relative_pose(gi, gj))
            rot.append(r)
            trans.append(t)
    model.train(was_training)
    result = {k: v / len(pairs) for k, v in sums.items()}
    if passed:
        result["check_pass_rate"] = float(np.mean(passed))
    if rot:
        result.update(rot_err_deg_median=float(np.median(rot)), trans_err_m_median=float(np.median(trans)))
    return result


def _model_frame(inputs: ModelInputs, sequence: Sequence, i: int) -> Frame:
    """Frame i of sequence 0 of ``inputs`` at the model's input size (for the geometric check)."""
    color, depth, K = inputs.frame(0, i)
    h, w = depth.shape
    intrinsics = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), w, h)
    return Frame(i, float(sequence.timestamps[i]), color, depth, intrinsics)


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
    tcfg = config.train
    mcfg = training_model_config(config.model, init_checkpoint)
    model = _initial_model(mcfg, init_checkpoint, tcfg.seed)
    inputs = ModelInputs([sequence], mcfg.image_height, mcfg.image_width, limit=tcfg.cache_frames)
    init = str(init_checkpoint) if init_checkpoint is not None else "random-init"
    check = GeometricCheck(config.register.check)
    budget, reason = float("inf"), ""
    if tcfg.budget > 0:
        budget, reason = _budget(sequence, config, model, inputs, mcfg, check, time.perf_counter() - start)
    if reason:
        logger.info("train stage: %s", reason)
        seconds = time.perf_counter() - start
        return AdaptResult("", init, 0, seconds=seconds, adopted=False, reason=reason, budget_seconds=budget)
    min_steps = min(tcfg.min_steps, tcfg.steps)
    gap, gap_pass = overlapping_gap(model, sequence, inputs, tcfg, check, mcfg.seed)
    pairs = evaluation_pairs(len(sequence), gap, tcfg.val_pairs)
    t0 = time.perf_counter()
    before = evaluate_model(model, sequence, pairs, mcfg.seed, check, inputs)
    evaluation_s = time.perf_counter() - t0

    def report(p: TrainProgress) -> None:
        if progress is not None:
            progress(p.step, p.steps)

    trained = train(
        [sequence],
        replace(config, train=replace(tcfg, frame_gap=gap)),
        work_dir,
        model_config=mcfg,
        resume=True,
        progress=report,
        init_checkpoint=init_checkpoint,
        held_out={(0, f) for pair in pairs for f in pair},
        max_seconds=budget - (time.perf_counter() - start) - evaluation_s,  # room for the evaluation after
        min_steps=min_steps,
    )
    after: dict[str, float] = {}
    if trained.steps >= min_steps:  # else not adopted whatever the loss: no second evaluation
        after_model = model_from_checkpoint(load_checkpoint(trained.model_path, MODEL_VERSION))
        after = evaluate_model(after_model, sequence, pairs, mcfg.seed, check, inputs)
    reason = adoption_problem(before, after, trained.steps, min_steps, tcfg.adopt_min_gain)
    result = AdaptResult(
        model_path=str(trained.model_path),
        init=init,
        steps=trained.steps,
        pairs=pairs,
        before=before,
        after=after,
        final_losses=trained.final_losses,
        seconds=time.perf_counter() - start,
        adopted=not reason,
        reason=reason,
        frame_gap=gap,
        gap_pass_rates=gap_pass,
        budget_seconds=budget if np.isfinite(budget) else None,
    )
    logger.info("adapted the model for %d steps at a gap of %d frames: %s -> %s", trained.steps, gap, before, after)
    if reason:
        logger.info("adapted weights not adopted: %s", reason)
    return result


def _budget(
    sequence: Sequence,
    config: Config,
    model: RegistrationModel,
    inputs: ModelInputs,
    mcfg: ModelConfig,
    check: GeometricCheck,
    spent: float,
) -> tuple[float, str]:
    """(the stage's budget in seconds, why it does not train ('' when it does)) after ``spent`` seconds.

    It does not train when what is left of the budget cannot pay for ``train.min_steps`` steps of one timed step
    (the step not timed when nothing is left, its backward pass not when its forward pass alone is too long) and for
    the test-time pairs that adopting them needs: one gap's probes (``overlapping_gap``) and the held-back pairs
    evaluated before and after (one such pair timed, its frames decoded as theirs are). Without the pairs' share, a
    budget that bought the steps alone spent itself on the probes and the first evaluation and then stopped after a
    step (the kitchen: 4-6 s for nothing).
    """
    tcfg = config.train
    start = time.perf_counter()
    n = len(sequence)
    floor = frame_floor_seconds(sequence, config.fuse)
    budget = tcfg.budget * n * floor
    min_steps = min(tcfg.min_steps, tcfg.steps)
    # Counted at the longest gap, which leaves a short sequence the fewest pairs.
    test_pairs = len(evaluation_pairs(n, tcfg.frame_gap, _GAP_PROBES)) + 2 * len(
        evaluation_pairs(n, tcfg.frame_gap, tcfg.val_pairs)
    )

    def left() -> float:
        return budget - spent - (time.perf_counter() - start)

    step_s = pair_s = math.inf
    if left() > 0:
        pair = (0, min(tcfg.frame_gap, n - 1))
        step_s = seconds_per_step(model, inputs, pair, mcfg, tcfg, limit=left() / min_steps)
        if left() >= min_steps * step_s:
            # Frames the step did not decode: the probes and held-back pairs decode theirs too.
            far = (max(0, n - 1 - pair[1]), n - 1)
            t0 = time.perf_counter()
            evaluate_model(model, sequence, [far], mcfg.seed, check, inputs)
            pair_s = time.perf_counter() - t0
            if left() >= min_steps * step_s + test_pairs * pair_s:
                return budget, ""
    steps = f"{min_steps} steps" + (f" of {step_s:.2f} s or more" if math.isfinite(step_s) else "")
    if math.isfinite(pair_s):
        steps += f" and {test_pairs} test-time pairs of {pair_s:.2f} s to choose and judge them"
    return budget, (
        f"not trained: its budget of {budget:.1f} s (train.budget {tcfg.budget} x {n} frames x "
        f"{1000 * floor:.0f} ms to decode and fuse a frame) buys fewer than {steps}"
    )


def overlapping_gap(
    model: RegistrationModel,
    sequence: Sequence,
    inputs: ModelInputs,
    tcfg: TrainConfig,
    check: GeometricCheck,
    seed: int,
) -> tuple[int, dict[str, float]]:
    """The frame gap of the training pairs, and the check pass rate measured at each gap tried.

    Gaps from ``train.frame_gap`` down by halves (``budget.candidate_gaps``); the first at which the starting
    model's test-time pose passes ``check`` on at least half of ``_GAP_PROBES`` pairs spread over the sequence
    (the shortest gap tried when none does).
    """
    rates: dict[str, float] = {}
    gaps = candidate_gaps(tcfg.frame_gap, len(sequence))
    for gap in gaps:
        probe = evaluation_pairs(len(sequence), gap, _GAP_PROBES)
        rates[str(gap)] = evaluate_model(model, sequence, probe, seed, check, inputs).get("check_pass_rate", 0.0)
        if rates[str(gap)] >= 0.5:
            return gap, rates
    return gaps[-1], rates


def adoption_problem(
    before: dict[str, float], after: dict[str, float], steps: int, min_steps: int, min_gain: float
) -> str:
    """Why the adapted weights are not adopted ('' when they are): fewer than ``min_steps`` steps fit the budget,
    the held-back pairs' loss fell by less than ``min_gain`` (a fraction), or their check pass rate fell."""
    if steps < min_steps:
        return f"only {steps} steps fitted the budget (train.min_steps {min_steps})"
    gain = loss_gain(before, after)
    if gain is not None and gain < min_gain:
        return f"the held-back pairs' loss fell by {100 * gain:.1f}% (train.adopt_min_gain {100 * min_gain:.1f}%)"
    rate_before, rate_after = before.get("check_pass_rate"), after.get("check_pass_rate")
    if rate_before is not None and rate_after is not None and rate_after < rate_before:
        return f"the held-back pairs' check pass rate fell from {rate_before:.2f} to {rate_after:.2f}"
    return ""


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
