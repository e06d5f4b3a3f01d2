"""The recipe of the shipped checkpoint (recon/weights/default.pt): cpu preset, seeded, no pose labels.

Training data (no poses are read for the loss): every shared real sequence long enough for the pairs, less the
frames the benchmarks evaluate on: 7-Scenes RedKitchen frames 0-799, SUN3D study room fragment 1, ICL-NUIM
livingroom1 (TUM fr1/desk's 9 frames and open3d-samples' 5 are shorter than the pairs' gaps; SUN3D fragment 2
and RedKitchen 800-999 are the held-out test frames). Validation (monitoring only, never used for the loss):
RedKitchen frames 800-999. The gaps, augmentations and steps are the --set overrides of the README's recipe.

    .venv/bin/python pipelines/train_default/train.py --out /path/outside/the/repo
    cp /path/outside/the/repo/model.pt recon/weights/default.pt

Rerunning into the same --out resumes from its last checkpoint.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from recon.config import load_config
from recon.io import open_sequence
from recon.train import train

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="checkpoint folder (keep it outside the repo)")
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--init", type=Path, help="start from these weights (a model.pt), not random init")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")

    config = load_config([ROOT / "configs" / "cpu.yaml"], args.overrides)
    kitchen = open_sequence(args.data / "7scenes-redkitchen")
    sequences = [
        kitchen.select(range(800)),
        open_sequence(args.data / "sun3d-studyroom" / "fragment-1-rgbd-frames"),
        open_sequence(args.data / "icl-livingroom1", intrinsics="icl-nuim"),
    ]

    def report(progress) -> None:  # noqa: ANN001  (TrainProgress)
        print(
            f"step {progress.step}/{progress.steps} loss {progress.losses.get('total', float('nan')):.4f} "
            f"{progress.pairs_per_s:.2f} pairs/s eta {progress.eta_s / 60:.1f} min"
            + (f" val {progress.validation}" if progress.validation else ""),
            flush=True,
        )

    result = train(
        sequences,
        config,
        args.out,
        val_sequences=[kitchen.select(range(800, 1000))],
        progress=report,
        init_checkpoint=args.init,
    )
    print(result, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
