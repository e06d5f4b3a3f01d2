"""The built-in example end to end: what the README's first command runs."""

from __future__ import annotations

from pathlib import Path

from recon.demo import demo_config, run_demo
from recon.io.formats.mesh import read_mesh


def test_demo_reconstructs_the_synthetic_room_and_reuses_it(tmp_path: Path) -> None:
    config = demo_config(["train.steps=2", "train.val_pairs=2", "train.budget=0"])
    first = run_demo(tmp_path, n_frames=24, size=(160, 120), config=config)
    assert (first.sequence_dir / "rgb.txt").is_file()
    assert first.run.ate_rmse_m is not None and first.run.ate_rmse_m < 0.01  # exact poses, textured room
    assert {s.name: s.status for s in first.run.stages}["train"] == "ran"
    mesh = read_mesh(first.run.out_dir / "mesh.ply")
    assert len(mesh.triangles) > 1000

    again = run_demo(tmp_path, n_frames=24, size=(160, 120), config=config)
    assert all(stage.status == "cached" for stage in again.run.stages)
    assert (first.sequence_dir / "rgb.txt").stat().st_mtime_ns == (again.sequence_dir / "rgb.txt").stat().st_mtime_ns
