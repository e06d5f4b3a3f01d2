"""Which model weights the train and register stages use, and the pairwise method built from them.

The train stage starts from ``register.checkpoint`` (a ``model.pt`` path, or ``random-init``), else the shipped
weights (``SHIPPED_WEIGHTS``), else a random init. The register and loops stages use the train stage's adapted
weights where it ran and adopted them, else ``register.checkpoint`` / the shipped weights; methods other than
``learned`` use no weights. Nothing here imports torch: the learned method loads it when built.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from recon.config import Config, ModelConfig
from recon.pairwise.base import PairwiseMethod
from recon.rundir import sha256_file

__all__ = [
    "SHIPPED_WEIGHTS",
    "file_fingerprint",
    "init_checkpoint",
    "make_base_method",
    "register_checkpoint",
    "train_skip_reason",
]

logger = logging.getLogger(__name__)

SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "default.pt"
"""The shipped model (``recon.pairwise.learned.DEFAULT_WEIGHTS``; named here so torch loads only when used)."""


def train_skip_reason(config: Config, n_frames: int) -> str | None:
    """Why the train stage does not run on a sequence of ``n_frames``, or None. A sequence too short for one
    training pair is still reconstructed, with the model as shipped. Only ``register.method=learned`` uses the
    adapted weights (a ``learned`` fallback loads the file weights: ``make_fallback_method``), so another method
    does not pay for training them."""
    if config.train.steps <= 0:
        return "train.steps=0"
    if n_frames <= config.train.frame_gap:
        return f"{n_frames} frames: too short for training pairs {config.train.frame_gap} frames apart"
    if config.register.method != "learned":
        return f"register.method={config.register.method} does not use the trained model"
    return None


def init_checkpoint(config: Config) -> Path | None:
    """The weights the train stage starts from: ``register.checkpoint``, else the shipped ones, else None (random)."""
    ref = config.register.checkpoint
    if ref == "random-init":
        return None
    if ref:
        return Path(ref)
    return SHIPPED_WEIGHTS if SHIPPED_WEIGHTS.is_file() else None


def register_checkpoint(config: Config, adopted: Path | None) -> tuple[str, Path | None]:
    """(kind, path) of the register stage's weights: ``adapted`` / ``random-init`` / ``file`` / ``none`` (a method
    other than ``learned``). adopted: the train stage's ``model.pt`` when it ran and its weights were adopted."""
    reg = config.register
    if reg.method != "learned":
        return "none", None
    if adopted is not None:
        return "adapted", adopted
    if reg.checkpoint == "random-init":
        return "random-init", None
    return "file", Path(reg.checkpoint) if reg.checkpoint else SHIPPED_WEIGHTS


def make_base_method(config: Config, kind: str, path: Path | None) -> PairwiseMethod:
    """The ``register.method`` pairwise method with the weights ``register_checkpoint`` chose."""
    from recon.pairwise import make_method

    model, threads = config.model, config.run.num_threads
    if kind == "none":
        return make_method(config.register.method)
    if kind == "random-init":
        return make_method("learned", random_init=True, seed=model.seed, config=model, num_threads=threads)
    return make_method("learned", checkpoint=path, num_threads=threads, **_model_options(model))


def make_fallback_method(config: Config) -> PairwiseMethod | None:
    """The ``register.fallback_method`` pairwise method, or None ('', ``none`` or the same as ``register.method``).
    A ``learned`` fallback loads ``register.checkpoint`` or the shipped weights (never the train stage's)."""
    name = config.register.fallback_method
    if name in ("", "none") or name == config.register.method:
        return None
    if name != "learned":
        from recon.pairwise import make_method

        return make_method(name)
    ref = config.register.checkpoint
    if ref == "random-init":
        return make_base_method(config, "random-init", None)
    return make_base_method(config, "file", Path(ref) if ref else SHIPPED_WEIGHTS)


def file_fingerprint(path: Path) -> str:
    """SHA-256 of a checkpoint file, or a marker naming it when it is missing (loading it then fails clearly)."""
    return sha256_file(path) if path.is_file() else f"missing:{path}"


def _model_options(model: ModelConfig) -> dict[str, Any]:
    """The ``model`` fields set away from their defaults, minus the architecture (it comes from the checkpoint)."""
    from recon.model.network import ARCHITECTURE_FIELDS

    defaults = dataclasses.asdict(ModelConfig())
    return {k: v for k, v in dataclasses.asdict(model).items() if v != defaults[k] and k not in ARCHITECTURE_FIELDS}


@contextmanager
def roll_searching(method: PairwiseMethod, on: bool) -> Iterator[None]:
    """Inside, the learned method's roll search (``model.roll_search_test``) is on or off; another method is left
    as it is. The loops stage's candidates are searched only with ``loops.roll_search``."""
    if not hasattr(method, "roll_search"):
        yield
        return
    saved, method.roll_search = method.roll_search, on
    try:
        yield
    finally:
        method.roll_search = saved
