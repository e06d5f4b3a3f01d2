"""What the train stage of ``recon run`` may spend, and on which pairs, both measured on the sequence itself.

- The time budget: ``train.budget`` times a lower bound of the other stages' time. Every frame of a default run
  is decoded and integrated into the fuse stage's TSDF at least once, so ``n_frames`` times that per-frame floor
  (measured here on a few of the sequence's own frames) bounds the other stages from below on any machine, and a
  budget that is a fraction of it stays within that fraction of them. (Here, AMD EPYC without native bf16: the
  floor is about 30 ms a frame and the other stages take about 6 times it.)
- The cost of a training step: one step timed on a pair of the sequence, so that a budget too small for
  ``train.min_steps`` steps is known before any is spent.
- The frame gap of the training pairs: the longest of ``train.frame_gap``, its half, its quarter, ... down to 1 at
  which the starting model's own test-time pose of most sample pairs passes the register stage's geometric check
  (``register.check``), so that pairs overlap whatever the frame rate or the speed of the camera (no pose labels).
"""

from __future__ import annotations

import copy
import math
import time
from functools import partial

import numpy as np
import torch

from recon.config import FuseConfig, ModelConfig, TrainConfig
from recon.errors import InputError
from recon.model import RegistrationModel
from recon.model.losses import render_losses
from recon.train.loop import ModelInputs, augment
from recon.tsdf import TsdfVolume
from recon.types import Frame, Sequence

__all__ = ["candidate_gaps", "frame_floor_seconds", "seconds_per_step"]


_PROBE_FRAMES = 3
"""Frames (spread over the sequence) timed for the per-frame floor."""


def frame_floor_seconds(sequence: Sequence, fuse: FuseConfig, probes: int = _PROBE_FRAMES) -> float:
    """Median seconds to decode one frame of ``sequence`` and integrate it into a TSDF at ``fuse``'s settings.

    The frames are integrated at the identity into a scratch volume (the cost of integration depends on the
    voxels a frame touches, not on where it lands) of just the blocks they touch: a volume of ``fuse.block_count``
    blocks (200 MB at the defaults) took 0.1 s to allocate alone on the machine and 1-2.5 s beside a benchmark, for
    the 2,000-6,000 blocks three frames touch. 0.0 when no probe frame can be decoded.
    """
    picks = np.unique(np.linspace(0, len(sequence) - 1, max(probes, 1)).round().astype(int))
    decoded: list[tuple[Frame, float]] = []
    for i in picks:
        start = time.perf_counter()
        try:
            decoded.append((sequence[int(i)], time.perf_counter() - start))
        except InputError:
            continue  # reported by the stages that read it
    scratch = partial(
        TsdfVolume,
        fuse.voxel_size,
        fuse.trunc_voxel_multiplier,
        fuse.depth_min,
        fuse.depth_max,
        fuse.block_resolution,
        device=fuse.device,
    )
    counter = scratch(block_count=1)
    blocks = sum(counter.blocks_touched(f.depth, np.eye(4), f.intrinsics) for f, _ in decoded)
    volume = scratch(block_count=max(blocks, 1))
    seconds = []
    for frame, decode_seconds in decoded:
        start = time.perf_counter()
        volume.integrate(frame.color, frame.depth, np.eye(4), frame.intrinsics)
        seconds.append(decode_seconds + time.perf_counter() - start)
    return float(np.median(seconds)) if seconds else 0.0


def seconds_per_step(
    model: RegistrationModel,
    inputs: ModelInputs,
    pair: tuple[int, int],
    mcfg: ModelConfig,
    tcfg: TrainConfig,
    limit: float = math.inf,
) -> float:
    """Seconds of one training step as the training loop takes it: ``train.batch_size`` pairs of sequence 0 of
    ``inputs`` (``pair`` and the pairs after it, each frame decoded here as the loop decodes the frames it draws),
    augmented, forward, losses and backward, timed on a copy of ``model`` (a training forward moves BatchNorm's
    statistics). Timed on one decoded pair copied, a step read half of the loop's (0.23 against 0.48 s a step on
    the kitchen), and a budget that looked big enough stopped after a few steps.

    Where a lower bound of the step already exceeds ``limit`` seconds, that bound: the encoder alone on the step's
    ``2 x batch_size`` images (random ones, no gradient: no frame decoded), then the step up to its losses without
    the backward pass. A caller asking whether a step fits ``limit`` has its answer; on a short sequence, whose
    budget buys steps of a few ms, the encoder's 60-80 ms answer it here (the step up to its losses took 0.3-0.5 s).
    """
    probe = copy.deepcopy(model).train()
    if math.isfinite(limit):
        device = next(probe.parameters()).device
        images = torch.rand(2 * max(tcfg.batch_size, 1), 3, mcfg.image_height, mcfg.image_width, device=device)
        start = time.perf_counter()
        with torch.no_grad():
            probe.encoder(images)
        if (encoder := time.perf_counter() - start) > limit:
            return encoder
    i, j = pair
    last = len(inputs.sequences[0]) - 1
    triples = [(0, min(i + k, last), min(j + k, last)) for k in range(max(tcfg.batch_size, 1))]
    generator = torch.Generator().manual_seed(tcfg.seed)
    start = time.perf_counter()
    batch, model_inputs = augment(inputs.batch(triples, torch.device("cpu")), tcfg, generator)
    result = probe(*model_inputs, stage="train", generator=generator)
    loss = render_losses(result, *batch, mcfg, tcfg.min_agreement).total
    if (forward := time.perf_counter() - start) > limit:
        return forward
    loss.backward()
    return time.perf_counter() - start


def candidate_gaps(longest: int, n_frames: int) -> list[int]:
    """``longest``, its half, its quarter, ... down to 1 (each < n_frames), longest first."""
    gaps, gap = [], max(1, min(int(longest), n_frames - 1))
    while True:
        gaps.append(gap)
        if gap == 1:
            return gaps
        gap = max(1, gap // 2)
