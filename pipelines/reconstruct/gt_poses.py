"""Fuse a sequence at its ground-truth poses with recon's own TSDF fusion: the benchmark's mesh reference.

Glue only: ``recon.stages.fuse.fuse_frames`` with the pipeline's default ``fuse`` configuration
(``recon.config.load_config().fuse``, the same section ``recon run`` uses), every frame that has a ground-truth
pose, at that pose. Writes into ``OUT``: ``mesh.ply`` (world frame of the ground truth, metres),
``trajectory.tum`` (the ground-truth poses of the fused frames) and ``report.json`` (frames, fuse seconds, mesh
size, the fuse configuration).

    python pipelines/reconstruct/gt_poses.py SEQUENCE --out DIR

``run.py`` runs it as a child process (variant ``gt-poses``), so its wall time and peak memory are its own.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from recon.config import load_config
from recon.io import open_sequence
from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.mesh import write_mesh
from recon.io.formats.trajectory import write_tum
from recon.stages.fuse import fuse_frames
from recon.types import Frame, Trajectory


def fuse_ground_truth(sequence_path: Path, out: Path) -> dict[str, object]:
    """Fuse every ground-truth-posed frame of ``sequence_path`` into ``out/mesh.ply``; returns the report."""
    start = time.perf_counter()
    sequence = open_sequence(sequence_path)
    if not sequence.has_ground_truth:
        raise SystemExit(f"{sequence_path}: no ground-truth poses to fuse")
    gt = sequence.ground_truth
    index = np.asarray(sequence.ground_truth_index, dtype=np.int64)
    config = load_config().fuse  # the pipeline's default fuse section

    def frames() -> Iterator[Frame]:
        for i in index:
            yield sequence[int(i)]

    fuse_start = time.perf_counter()
    mesh = fuse_frames(frames(), gt.poses, sequence.intrinsics, config)
    fuse_s = time.perf_counter() - fuse_start
    if mesh.is_empty:
        raise SystemExit(f"{sequence_path}: fusing at the ground-truth poses gave an empty mesh")
    out.mkdir(parents=True, exist_ok=True)
    write_mesh(out / "mesh.ply", mesh.vertices, mesh.triangles, mesh.colors)
    write_tum(out / "trajectory.tum", Trajectory(gt.timestamps, gt.poses))
    report = {
        "sequence": str(sequence_path),
        "frames": len(sequence),
        "frames_fused": len(index),
        "fuse_s": fuse_s,
        "wall_s": time.perf_counter() - start,
        "frames_per_second": len(index) / fuse_s if fuse_s > 0 else None,
        "mesh_vertices": len(mesh.vertices),
        "mesh_triangles": len(mesh.triangles),
        "fuse_config": dataclasses.asdict(config),
    }
    atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sequence", type=Path, help="a recon-readable sequence with ground-truth poses")
    parser.add_argument("--out", type=Path, required=True, help="folder for mesh.ply, trajectory.tum, report.json")
    args = parser.parse_args(argv)
    report = fuse_ground_truth(args.sequence, args.out)
    print(
        f"fused {report['frames_fused']}/{report['frames']} frames at ground-truth poses in {report['fuse_s']:.1f} s: "
        f"{report['mesh_vertices']} vertices -> {args.out / 'mesh.ply'}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
