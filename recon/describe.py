"""What ``recon info`` reports about a sequence."""

from __future__ import annotations

from typing import Any

import numpy as np

from recon.types import Sequence


def describe_sequence(sequence: Sequence, depth_samples: int = 8) -> dict[str, Any]:
    """Format, frame count, resolution, intrinsics, depth statistics and ground-truth presence.

    Depth statistics (metres, valid pixels only) come from ``depth_samples`` frames spread evenly over
    the sequence, so describing a long recording decodes only a few images.
    """
    k = sequence.intrinsics
    info: dict[str, Any] = {
        "name": sequence.name,
        "format": sequence.format,
        "frames": len(sequence),
        "width": k.width,
        "height": k.height,
        "fx": k.fx,
        "fy": k.fy,
        "cx": k.cx,
        "cy": k.cy,
        "distortion": list(k.distortion) if k.distortion else None,
        "has_ground_truth": sequence.has_ground_truth,
        "ground_truth_poses": len(sequence.ground_truth) if sequence.ground_truth is not None else 0,
    }
    if len(sequence):
        t = sequence.timestamps
        info["duration_s"] = float(t[-1] - t[0])
        picks = np.unique(np.linspace(0, len(sequence) - 1, min(depth_samples, len(sequence))).astype(int))
        valid = np.concatenate([d[d > 0] for d in (sequence.load(int(i))[1] for i in picks)])
        info["valid_depth_fraction"] = float(valid.size / (len(picks) * k.width * k.height))
        if valid.size:
            info["depth_min_m"] = float(valid.min())
            info["depth_median_m"] = float(np.median(valid))
            info["depth_max_m"] = float(valid.max())
    return info
