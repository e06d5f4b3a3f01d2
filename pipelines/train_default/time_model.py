"""Time the chosen config on these machines: median ms per inference pair, seconds per training step.

    /work/venv/bin/python pipelines/train_default/time_model.py [--config configs/cpu.yaml] [--steps 20]

Reads 7-Scenes RedKitchen frames from ../shared/data (relative to the project root). Prints only.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from recon.config import load_config
from recon.model.precision import cpu_summary, precision_report
from recon.pairwise.learned import LearnedRegistration
from recon.train import train
from recon.types import Frame, Intrinsics, Sequence

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"
INTRINSICS = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)


def load(i: int) -> tuple[np.ndarray, np.ndarray]:
    color = cv2.cvtColor(cv2.imread(str(DATA / f"frame-{i:06d}.color.jpg")), cv2.COLOR_BGR2RGB)
    raw = cv2.imread(str(DATA / f"frame-{i:06d}.depth.png"), cv2.IMREAD_UNCHANGED)
    depth = np.where(raw == 65535, 0, raw).astype(np.float32) / 1000.0
    return color, depth


def sequence(start: int, stop: int) -> Sequence:
    return Sequence(
        name=f"7scenes-{start}-{stop}",
        format="timing",
        intrinsics=INTRINSICS,
        timestamps=np.arange(stop - start) / 30.0,
        load=lambda i: load(start + i),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--config", type=Path, default=ROOT / "configs" / "cpu.yaml")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--steps", type=int, default=20, help="training steps to time (after 3 warm-up steps)")
    parser.add_argument("--pairs", type=int, default=12, help="inference pairs to time")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    config = load_config([args.config], args.overrides)
    torch.set_num_threads(args.threads)
    print(cpu_summary(precision_report(config.model.precision)))

    method = LearnedRegistration.from_random_init(0, config.model)
    frames = [
        (Frame(i, 0.0, *load(i), INTRINSICS), Frame(i + 20, 0.0, *load(i + 20), INTRINSICS))
        for i in range(0, 40 * args.pairs, 40)
    ]
    method.register(*frames[0])  # warm-up
    single = [method.register(a, b).seconds for a, b in frames]
    start = time.perf_counter()
    method.register_many(frames)
    batched = (time.perf_counter() - start) / len(frames)
    print(
        f"inference: median {1000 * np.median(single):.0f} ms/pair one at a time, "
        f"{1000 * batched:.0f} ms/pair batched (batch {method.batch_size}), threads {args.threads}"
    )

    config.train.steps = args.steps + 3
    config.train.log_every = 1
    config.train.val_every = 0
    config.train.checkpoint_every = 10**9
    config.train.num_threads = args.threads
    with tempfile.TemporaryDirectory() as tmp:
        train([sequence(0, 200)], config, tmp, resume=False)
        rows = [json.loads(line) for line in (Path(tmp) / "log.jsonl").read_text().splitlines()]
    sps = [r["seconds_per_step"] for r in rows[3:]]
    print(
        f"training: median {np.median(sps):.3f} s/step (batch {config.train.batch_size}, "
        f"{config.train.batch_size / np.median(sps):.1f} pairs/s), {config.train.steps - 3} steps timed; "
        f"{np.median(sps) * 3500 / 60:.0f} min for 3,500 steps"
    )


if __name__ == "__main__":
    main()
