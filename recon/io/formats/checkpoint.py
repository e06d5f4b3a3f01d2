"""Model checkpoints: one ``torch.save`` dict, written atomically, validated on load.

A checkpoint holds ``format`` (this file's layout), ``model_version`` (the network's), the model
config (architecture + defaults), the training config, the training data list, the step, the
weights and, for resuming, the optimizer and random-generator states.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path
from typing import Any

import torch

from recon.errors import CheckpointError
from recon.io.formats.atomic import atomic_write_bytes

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
REQUIRED_KEYS = ("format", "model_version", "model_config", "model", "step")


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (with ``format`` added) to ``path`` atomically: temp file, fsync, rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {"format": CHECKPOINT_FORMAT, **payload}
    buffer = io.BytesIO()
    torch.save(data, buffer)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def load_checkpoint(path: str | Path, model_version: int | None = None) -> dict[str, Any]:
    """Read and check a checkpoint; CheckpointError naming the file for anything wrong.

    ``model_version``: the version the caller's network has; a checkpoint of another one is refused
    (its weights would load with another meaning, or not at all).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        # weights_only: a checkpoint is data; never execute pickled code from a downloaded file.
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or any(k not in data for k in REQUIRED_KEYS):
        raise CheckpointError(f"{path}: not a recon checkpoint (missing {', '.join(REQUIRED_KEYS)})")
    if data["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {data['format']}, this recon reads {CHECKPOINT_FORMAT}")
    if model_version is not None and data["model_version"] != model_version:
        raise CheckpointError(
            f"{path}: checkpoint is for model version {data['model_version']}, this recon has version {model_version}"
        )
    return data
