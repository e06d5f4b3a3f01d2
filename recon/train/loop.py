"""Unsupervised training of the registration model on raw RGB-D sequences (no pose labels).

``train(sequences, config, out_dir)`` samples pairs ``frame_gap`` frames apart, renders each view
from the other's cloud with the estimated pose and minimises the photometric, depth and
correspondence losses (Adam). Ground truth is never read for the loss; where validation sequences
carry it, it is used for a monitoring metric only.

Output folder: ``checkpoint.pt`` (latest, with optimizer and generator state, for resuming),
``model.pt`` (final weights + configs, what ``LearnedRegistration`` loads), ``log.jsonl`` (one line
per logged step / validation), ``curves.png``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from recon.config import Config, ModelConfig, TrainConfig
from recon.errors import CheckpointError, ReconError
from recon.geometry import relative_pose, rotation_angle_deg
from recon.io.formats.checkpoint import load_checkpoint, save_checkpoint
from recon.model import MODEL_VERSION, RegistrationModel
from recon.model.augment import blur, jitter_photometric, roll_views
from recon.model.inputs import resize_frame, to_batch
from recon.model.losses import render_losses
from recon.model.network import stored_model_config
from recon.types import Sequence

logger = logging.getLogger(__name__)


@dataclass
class TrainProgress:
    """Reported after every logged step: losses are the mean since the last report."""

    step: int
    steps: int
    losses: dict[str, float]
    pairs_per_s: float
    seconds_per_step: float
    elapsed_s: float
    eta_s: float
    validation: dict[str, float] | None = None


@dataclass
class TrainResult:
    """Where the run's files are and how it ended."""

    out_dir: Path
    model_path: Path
    checkpoint_path: Path
    log_path: Path
    plot_path: Path | None
    steps: int
    final_losses: dict[str, float] = field(default_factory=dict)
    last_validation: dict[str, float] | None = None


def select_device(name: str) -> torch.device:
    """``auto``: the first CUDA device when present, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class ModelInputs:
    """The model's inputs: frames of a list of sequences resized to its input size, decoded once and kept.

    Not ``recon.framecache.FrameCache`` (full-resolution frames of one sequence, LRU): training samples pairs all
    over several sequences and needs the small resized arrays only. Reads only ``Sequence.load`` (images), never
    ground truth.
    """

    def __init__(self, sequences: list[Sequence], height: int, width: int, limit: int = 4000) -> None:
        self.sequences, self.height, self.width, self.limit = sequences, height, width, limit
        self.cache: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def frame(self, s: int, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Resized (color (H, W, 3) uint8, depth (H, W) metres, K (3, 3)) of frame i of sequence s."""
        key = (s, i)
        if key not in self.cache:
            color, depth = self.sequences[s].load(i)
            item = resize_frame(color, depth, self.sequences[s].intrinsics, self.height, self.width)
            if len(self.cache) >= self.limit:
                self.cache.pop(next(iter(self.cache)))
            self.cache[key] = item
        return self.cache[key]

    def batch(self, triples: list[tuple[int, int, int]], device: torch.device) -> tuple[torch.Tensor, ...]:
        """(rgb_a, depth_a, K_a, rgb_b, depth_b, K_b) tensors for (sequence, i, j) pairs."""
        fa = [self.frame(s, i) for s, i, _ in triples]
        fb = [self.frame(s, j) for s, _, j in triples]
        return to_batch(*zip(*fa, strict=True), device=device) + to_batch(*zip(*fb, strict=True), device=device)


class PairSampler:
    """Random pairs (i, i + gap) from a list of sequences; ReconError for a sequence with no pair.

    held_out: (sequence, frame) that no pair may use (the train stage's evaluation frames); a draw that uses one
    is drawn again (the draws of a sampler without any are unchanged).
    """

    _REDRAWS = 100

    def __init__(
        self, sequences: list[Sequence], gap: int, jitter: int = 0, held_out: set[tuple[int, int]] | None = None
    ) -> None:
        if gap < 1 or jitter < 0 or jitter >= gap:
            raise ReconError(f"frame_gap must be >= 1 and gap_jitter in [0, frame_gap): {gap}, {jitter}")
        for seq in sequences:
            if len(seq) <= gap:
                raise ReconError(f"sequence {seq.name!r} has {len(seq)} frames, too short for pairs {gap} frames apart")
        self.lengths = [len(s) for s in sequences]
        self.gap, self.jitter = gap, jitter
        self.held_out = held_out or set()
        self.starts = np.cumsum([0] + [n - gap for n in self.lengths])

    def sample(self, batch: int, generator: torch.Generator) -> list[tuple[int, int, int]]:
        """``batch`` (sequence, i, j) triples, j - i = gap (+- jitter), drawn with ``generator``."""
        out = self._draw(batch, generator)
        for _ in range(self._REDRAWS):
            kept = [t for t in out if (t[0], t[1]) not in self.held_out and (t[0], t[2]) not in self.held_out]
            if len(kept) == len(out):
                break
            out = kept + self._draw(batch - len(kept), generator)
        return out

    def _draw(self, batch: int, generator: torch.Generator) -> list[tuple[int, int, int]]:
        flat = torch.randint(0, int(self.starts[-1]), (batch,), generator=generator).tolist()
        jit = torch.randint(-self.jitter, self.jitter + 1, (batch,), generator=generator).tolist()
        out = []
        for f, d in zip(flat, jit, strict=True):
            s = int(np.searchsorted(self.starts, f, side="right")) - 1
            i = f - int(self.starts[s])
            j = min(max(i + self.gap + d, i + 1), self.lengths[s] - 1)
            out.append((s, i, j))
        return out


def _validation_pairs(sequences: list[Sequence], gap: int, count: int) -> list[tuple[int, int, int]]:
    """Up to ``count`` evenly spread (sequence, i, i + gap) pairs whose frames both have ground truth."""
    pairs = [
        (s, i, i + gap)
        for s, seq in enumerate(sequences)
        for i in range(0, len(seq) - gap)
        if seq.gt_pose(i) is not None and seq.gt_pose(i + gap) is not None
    ]
    if len(pairs) <= count:
        return pairs
    return [pairs[k] for k in np.linspace(0, len(pairs) - 1, count).round().astype(int)]


def pose_errors(T_a_b: np.ndarray, gt_a_b: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres) of an estimated ``T_a_b`` (4, 4) against the truth."""
    rot = float(rotation_angle_deg(T_a_b[:3, :3] @ gt_a_b[:3, :3].T))
    return rot, float(np.linalg.norm(T_a_b[:3, 3] - gt_a_b[:3, 3]))


def validate(
    model: RegistrationModel, sequences: list[Sequence], pairs: list[tuple[int, int, int]], device: torch.device
) -> dict[str, float]:
    """Pose error of the test-time model on ground-truth pairs (monitoring only, never a loss)."""
    if not pairs:
        return {}
    frames = ModelInputs(sequences, model.config.image_height, model.config.image_width)
    was_training = model.training
    model.eval()
    rot, trans = [], []
    with torch.no_grad():
        for s, i, j in pairs:
            out = model(*frames.batch([(s, i, j)], device), stage="test", generator=torch.Generator().manual_seed(0))
            gt = relative_pose(sequences[s].gt_pose(i), sequences[s].gt_pose(j))
            r, t = pose_errors(out.T_a_b[0].cpu().numpy(), gt)
            rot.append(r)
            trans.append(t)
    model.train(was_training)
    r, t = np.array(rot), np.array(trans)
    return {
        "val_rot_deg_median": float(np.median(r)),
        "val_trans_m_median": float(np.median(t)),
        "val_rot_acc_5deg": float(np.mean(r < 5)),
        "val_trans_acc_5cm": float(np.mean(t < 0.05)),
    }


def augment(
    batch: tuple[torch.Tensor, ...], tcfg: TrainConfig, generator: torch.Generator
) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    """(the pair as the losses see it, the pair as the model sees it) under ``train``'s augmentations.

    batch: (rgb_a, depth_a, K_a, rgb_b, depth_b, K_b). View b is rolled (``train.roll_deg``) for both, being a
    different but exact view; brightness / contrast (``train.photometric``) and blur (``train.blur_probability``)
    change only the model's input. Draws nothing from ``generator`` with every augmentation off.
    """
    rgb_a, depth_a, K_a, rgb_b, depth_b, K_b = batch
    B = rgb_a.shape[0]
    if tcfg.roll_deg > 0:
        angles = tcfg.roll_deg * (2 * torch.rand(B, generator=generator) - 1)
        rgb_b, depth_b = roll_views(rgb_b, depth_b, K_b, angles)
    clean = (rgb_a, depth_a, K_a, rgb_b, depth_b, K_b)
    seen_a, seen_b = rgb_a, rgb_b
    if tcfg.photometric > 0:
        seen_a, seen_b = (
            jitter_photometric(seen_a, tcfg.photometric, generator),
            jitter_photometric(seen_b, tcfg.photometric, generator),
        )
    if tcfg.blur_probability > 0:
        seen_a = blur(seen_a, torch.rand(B, generator=generator) < tcfg.blur_probability)
        seen_b = blur(seen_b, torch.rand(B, generator=generator) < tcfg.blur_probability)
    return clean, (seen_a, depth_a, K_a, seen_b, depth_b, K_b)


def _split_config(config: Config | TrainConfig, model_config: ModelConfig | None) -> tuple[ModelConfig, TrainConfig]:
    if isinstance(config, Config):
        return (model_config or config.model), config.train
    return (model_config or ModelConfig()), config


def train(
    sequences: list[Sequence],
    config: Config | TrainConfig,
    out_dir: str | Path,
    *,
    model_config: ModelConfig | None = None,
    val_sequences: list[Sequence] | None = None,
    resume: bool = True,
    progress: Callable[[TrainProgress], None] | None = None,
    init_checkpoint: str | Path | None = None,
    held_out: set[tuple[int, int]] | None = None,
    max_seconds: float | None = None,
    min_steps: int = 0,
) -> TrainResult:
    """Train the model on ``sequences`` for ``config.train.steps`` steps, writing into ``out_dir``.

    config: a whole ``Config`` (its ``model`` and ``train`` sections are used) or a ``TrainConfig``
    (with ``model_config`` or the default ModelConfig). ``resume``: continue from
    ``out_dir/checkpoint.pt`` when it exists (same configs required; on CPU the continued run is
    bit-identical to an uninterrupted one). ``progress`` is called every ``log_every`` steps.
    ``init_checkpoint``: a ``model.pt``/``checkpoint.pt`` whose weights (not its optimizer) start the run
    when there is no checkpoint to resume from (fine-tuning, e.g. the shipped weights); its architecture
    must match the model config. held_out: (sequence, frame) no training pair uses (``PairSampler``).
    max_seconds: stop (checkpointed, ``TrainResult.steps`` below ``train.steps``) before a step that would end
    later than this many seconds after the first one began (which always runs); with ``min_steps``, also as soon as
    the steps done and those the rest of ``max_seconds`` buys at the mean step time fall short of it (a caller that
    needs that many would not use the result: on a shared machine a step can take 3x its timed probe).
    Raises ReconError for a sequence shorter than the frame gap, CheckpointError for a checkpoint
    that does not belong to this run.
    """
    mcfg, tcfg = _split_config(config, model_config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not sequences:
        raise ReconError("no training sequences given")
    device = select_device(tcfg.device)
    if tcfg.num_threads > 0:
        torch.set_num_threads(tcfg.num_threads)
    sampler = PairSampler(sequences, tcfg.frame_gap, tcfg.gap_jitter, held_out)
    frames = ModelInputs(sequences, mcfg.image_height, mcfg.image_width, tcfg.cache_frames)
    torch.manual_seed(tcfg.seed)
    model = RegistrationModel(mcfg).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=tcfg.lr, betas=(tcfg.beta1, tcfg.beta2))
    generator = torch.Generator().manual_seed(tcfg.seed)
    data_list = [{"name": s.name, "format": s.format, "source": s.source, "frames": len(s)} for s in sequences]
    ckpt_path, log_path = out / "checkpoint.pt", out / "log.jsonl"
    step, init = 0, None
    if resume and ckpt_path.exists():
        step, init = _resume(ckpt_path, model, optimizer, generator, mcfg, tcfg)
        logger.info("resuming %s at step %d", ckpt_path, step)
    elif init_checkpoint is not None:
        init = _load_weights(Path(init_checkpoint), model)
        logger.info("starting from the weights of %s", init_checkpoint)
    _truncate_log(log_path, step)
    val_seqs = [s for s in (val_sequences or []) if s.has_ground_truth]
    val_pairs = _validation_pairs(val_seqs, tcfg.frame_gap, tcfg.val_pairs)

    def payload(current: int, with_optimizer: bool) -> dict:
        data = {
            "model_version": MODEL_VERSION,
            "model_config": asdict(mcfg),
            "train_config": asdict(tcfg),
            "data": data_list,
            "init": init,
            "step": current,
            "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        }
        if with_optimizer:
            data["optimizer"] = optimizer.state_dict()
            data["generator"] = generator.get_state()
        return data

    model.train()
    sums: dict[str, float] = {}
    n_logged, t_window, t_start = 0, time.perf_counter(), time.perf_counter()
    start_step, last_val = step, None
    while step < tcfg.steps:
        if max_seconds is not None and step > start_step:
            elapsed = time.perf_counter() - t_start
            per_step = elapsed / (step - start_step)
            short = step + (max_seconds - elapsed) / per_step < min_steps
            if elapsed + per_step > max_seconds or short:
                why = f"cannot reach {min_steps} steps" if short else "budget spent"
                logger.info("training stops at step %d of %d: %s (%.1f s budget)", step, tcfg.steps, why, max_seconds)
                save_checkpoint(ckpt_path, payload(step, with_optimizer=True))
                break
        triples = sampler.sample(tcfg.batch_size, generator)
        batch, inputs = augment(frames.batch(triples, device), tcfg, generator)
        result = model(*inputs, stage="train", generator=generator)
        losses = render_losses(result, *batch, mcfg, tcfg.min_agreement)
        optimizer.zero_grad(set_to_none=True)
        losses.total.backward()
        grads_ok = all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in model.parameters())
        if grads_ok and math.isfinite(float(losses.total.detach())):
            if tcfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
            optimizer.step()
        else:  # a degenerate SVD (e.g. all weight on collinear points): skip rather than poison Adam
            logger.warning("step %d: non-finite loss or gradient, update skipped", step)
        step += 1
        for k, v in losses.as_floats().items():
            sums[k] = sums.get(k, 0.0) + v
        n_logged += 1
        val = None
        if val_pairs and tcfg.val_every > 0 and (step % tcfg.val_every == 0 or step == tcfg.steps):
            val = last_val = validate(model, val_seqs, val_pairs, device)
            _append_log(log_path, {"step": step, **val})
        if step % max(tcfg.log_every, 1) == 0 or step == tcfg.steps:
            now = time.perf_counter()
            sps = (now - t_window) / n_logged
            mean = {k: v / n_logged for k, v in sums.items()}
            _append_log(log_path, {"step": step, **mean, "seconds_per_step": sps})
            if progress is not None:
                progress(
                    TrainProgress(
                        step=step,
                        steps=tcfg.steps,
                        losses=mean,
                        pairs_per_s=tcfg.batch_size / max(sps, 1e-9),
                        seconds_per_step=sps,
                        elapsed_s=now - t_start,
                        eta_s=sps * (tcfg.steps - step),
                        validation=val,
                    )
                )
            logger.debug("step %d/%d %s", step, tcfg.steps, mean)
            sums, n_logged, t_window = {}, 0, now
        if step % max(tcfg.checkpoint_every, 1) == 0 or step == tcfg.steps:
            save_checkpoint(ckpt_path, payload(step, with_optimizer=True))
    model_path = save_checkpoint(out / "model.pt", payload(step, with_optimizer=False))
    plot_path = plot_curves(log_path, out / "curves.png")
    logger.info("trained %d steps (%d this run) into %s", step, step - start_step, out)
    final = _last_losses(log_path)
    return TrainResult(out, model_path, ckpt_path, log_path, plot_path, step, final, last_val)


def _resume(
    path: Path,
    model: RegistrationModel,
    optimizer: torch.optim.Optimizer,
    generator: torch.Generator,
    mcfg: ModelConfig,
    tcfg: TrainConfig,
) -> tuple[int, dict | None]:
    """Load the latest checkpoint into model, optimizer and generator; returns its step and ``init`` record."""
    data = load_checkpoint(path, MODEL_VERSION)
    if stored_model_config(data) != asdict(mcfg):
        raise CheckpointError(f"{path}: written with another model config; use another --out or resume=False")
    stored_train = {k: v for k, v in data.get("train_config", {}).items() if k != "steps"}
    if stored_train != {k: v for k, v in asdict(tcfg).items() if k != "steps"}:
        raise CheckpointError(f"{path}: written with another training config (only steps may change)")
    if "optimizer" not in data or "generator" not in data:
        raise CheckpointError(f"{path}: has no optimizer state to resume from")
    try:
        model.load_state_dict(data["model"])
        optimizer.load_state_dict(data["optimizer"])
        generator.set_state(data["generator"])
    except (RuntimeError, KeyError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: cannot resume ({str(exc).splitlines()[0]})") from None
    return int(data["step"]), data.get("init")


def _load_weights(path: Path, model: RegistrationModel) -> dict:
    """Load a checkpoint's model weights into ``model`` (CheckpointError when the architecture differs).

    Returns the lineage record stored as the new run's ``init``: that checkpoint's path, step, training
    config, data list and its own ``init`` (so a fine-tuned model names every run it descends from).
    """
    data = load_checkpoint(path, MODEL_VERSION)
    stored = data.get("model_config") or {}
    mismatch = [k for k, v in model.architecture().items() if k in stored and stored[k] != v]
    if mismatch:
        raise CheckpointError(f"{path}: another architecture ({', '.join(mismatch)} differ from the model config)")
    try:
        model.load_state_dict(data["model"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: weights do not fit the network ({str(exc).splitlines()[0]})") from None
    return {key: data.get(key) for key in ("train_config", "data", "step", "init")} | {"path": str(path)}


def _append_log(path: Path, record: dict) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def _read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines after ``step`` (written after the checkpoint a resumed run continues from)."""
    records = [r for r in _read_log(path) if r.get("step", 0) <= step]
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def _last_losses(path: Path) -> dict[str, float]:
    rows = [r for r in _read_log(path) if "total" in r]
    return {k: v for k, v in rows[-1].items() if k != "step"} if rows else {}


def plot_curves(log_path: Path, png_path: Path) -> Path | None:
    """Loss curves (and validation error where logged) as a PNG; None when there is nothing to plot."""
    rows = _read_log(log_path)
    train_rows = [r for r in rows if "total" in r]
    val_rows = [r for r in rows if "val_rot_deg_median" in r]
    if not train_rows:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2 if val_rows else 1, figsize=(11 if val_rows else 6, 4), squeeze=False)
    ax = axes[0, 0]
    steps = [r["step"] for r in train_rows]
    for key in ("total", "rgb", "depth", "corr"):
        ax.plot(steps, [r[key] for r in train_rows], label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    if val_rows:
        ax = axes[0, 1]
        vs = [r["step"] for r in val_rows]
        ax.plot(vs, [r["val_rot_deg_median"] for r in val_rows], label="median rotation error (deg)")
        ax.plot(vs, [100 * r["val_trans_m_median"] for r in val_rows], label="median translation error (cm)")
        ax.set_xlabel("step")
        ax.legend()
    fig.tight_layout()
    tmp = png_path.with_name(f".{png_path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(png_path)
    return png_path
