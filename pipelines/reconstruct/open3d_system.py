"""Open3D's reconstruction system (the 0.19 wheel's ``examples/reconstruction_system``) on a recon sequence.

Glue only, in three steps:

1. **convert** (this process, the recon environment): ``recon.io.open_sequence`` reads the sequence; every frame
   is written as ``dataset/color/NNNNNN.png`` (8-bit RGB) and ``dataset/depth/NNNNNN.png`` (uint16 millimetres,
   0 invalid, so ``depth_scale`` 1000 for every input: TUM's /5000 depth is rescaled here), with the sequence's
   pinhole intrinsics as ``dataset/intrinsic.json`` (Open3D ``PinholeCameraIntrinsic``: width, height, column-major
   ``intrinsic_matrix``; lens distortion is dropped, as recon's own fusion ignores it) and ``config.json``: the
   system's own v0.19 defaults (``initialize_config.py``) written out, plus the paths and
   ``python_multi_threading: false`` (see ``--threads``).
2. **run** (a child process in the *separate* open3d 0.19 environment, ``--open3d-python``):
   ``run_system.py --config config.json --make --register --refine --integrate``, found inside that environment's
   ``open3d`` package (``site-packages/open3d/examples/reconstruction_system/run_system.py``). Its wall time and
   peak memory (``ru_maxrss`` from ``os.wait4`` on that child; Linux counts the descendants it waited for) are
   recorded; its output goes to ``open3d_system.log``.
3. **read back**: ``dataset/scene/trajectory.log`` (written by ``integrate_scene.py``: one pose per frame, frame
   order, ``pose = T_scene_fragment @ T_fragment_frame``, camera-to-world in the scene frame, which is the first
   frame's camera) becomes ``trajectory.tum`` with the sequence's timestamps; ``dataset/scene/integrated.ply``
   (its legacy ``ScalableTSDFVolume`` mesh, voxel ``tsdf_cubic_size / 512`` = 5.9 mm, ``sdf_trunc`` 4 cm) is
   copied to ``mesh.ply``. ``report.json`` has the timings, the per-step seconds the system prints, the peak
   memory and the configuration. Metrics (ATE / RPE / mesh) are ``run.py``'s job.

    python pipelines/reconstruct/open3d_system.py SEQUENCE --out DIR [--open3d-python /work/o3d19-venv/bin/python]

Why 0.19: open3d 0.20's legacy ``ScalableTSDFVolume`` integrates nothing (an empty mesh), and the system uses it.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from recon.io import open_sequence
from recon.io.formats.atomic import atomic_write_text
from recon.io.formats.trajectory import read_log, write_tum
from recon.types import Intrinsics, Sequence, Trajectory

DEFAULT_OPEN3D_PYTHON = Path("/work/o3d19-venv/bin/python")
"""The open3d 0.19 environment's interpreter (``python3.11 -m venv /work/o3d19-venv``; see the README)."""

DEPTH_SCALE = 1000.0
"""Depth PNGs are written in millimetres."""

SYSTEM_DEFAULTS: dict[str, Any] = {
    "depth_map_type": "redwood",
    "n_frames_per_fragment": 100,
    "n_keyframes_per_n_frame": 5,
    "depth_min": 0.3,
    "depth_max": 3.0,
    "voxel_size": 0.05,
    "depth_diff_max": 0.07,
    "depth_scale": DEPTH_SCALE,
    "preference_loop_closure_odometry": 0.1,
    "preference_loop_closure_registration": 5.0,
    "tsdf_cubic_size": 3.0,
    "icp_method": "color",
    "global_registration": "ransac",
}
"""``initialize_config.py``'s defaults in open3d 0.19 (the same values as ``config/tutorial.json``), written out
so that the config file states what ran."""

STEPS = ("make", "register", "refine", "integrate")
STEP_LABELS = {
    "make": "Making fragments",
    "register": "Register fragments",
    "refine": "Refine registration",
    "integrate": "Integrate frames",
}
"""run_system.py's step flags and the labels of its ``Elapsed time`` summary."""


# ------------------------------------------------------------------------------------------- convert


def intrinsic_json(intrinsics: Intrinsics) -> dict[str, Any]:
    """Open3D ``PinholeCameraIntrinsic`` JSON: width, height and the 3x3 matrix in column-major order."""
    K = np.array(
        [[intrinsics.fx, 0.0, intrinsics.cx], [0.0, intrinsics.fy, intrinsics.cy], [0.0, 0.0, 1.0]], dtype=np.float64
    )
    return {"width": int(intrinsics.width), "height": int(intrinsics.height), "intrinsic_matrix": K.T.ravel().tolist()}


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres (0 invalid) -> uint16 millimetres, rounded; values beyond 65.534 m become 0 (invalid)."""
    mm = np.rint(np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0) * DEPTH_SCALE)
    mm[(mm < 0) | (mm > 65534)] = 0
    return mm.astype(np.uint16)


def write_layout(sequence: Sequence, dataset: Path) -> dict[str, Any]:
    """Write ``sequence`` as the system's input: ``color/``, ``depth/`` PNGs and ``intrinsic.json`` in ``dataset``.

    Frame k of the sequence becomes ``color/%06d.png`` / ``depth/%06d.png`` with k zero-padded (the system sorts
    file names alphanumerically, so file order is frame order). Returns what was written (frames, paths).
    """
    color_dir, depth_dir = dataset / "color", dataset / "depth"
    for folder in (color_dir, depth_dir):
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
    for k in range(len(sequence)):
        frame = sequence[k]
        name = f"{k:06d}.png"
        if not cv2.imwrite(str(color_dir / name), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {color_dir / name}")
        if not cv2.imwrite(str(depth_dir / name), depth_to_mm(frame.depth)):
            raise OSError(f"could not write {depth_dir / name}")
    intrinsic_path = dataset / "intrinsic.json"
    atomic_write_text(intrinsic_path, json.dumps(intrinsic_json(sequence.intrinsics), indent=2) + "\n")
    return {"frames": len(sequence), "path_dataset": str(dataset), "path_intrinsic": str(intrinsic_path)}


def system_config(dataset: Path, intrinsic_path: Path, name: str) -> dict[str, Any]:
    """The config JSON for run_system.py: v0.19 defaults, these paths, no Python multiprocessing."""
    return {
        "name": name,
        "path_dataset": str(dataset) + os.sep,  # the system joins file names onto it by string concatenation
        "path_intrinsic": str(intrinsic_path),
        **SYSTEM_DEFAULTS,
        "python_multi_threading": False,
    }


# ----------------------------------------------------------------------------------------------- run


def find_run_system(python: Path) -> Path:
    """run_system.py inside ``python``'s open3d package (found without importing open3d)."""
    code = (
        "import importlib.util; s = importlib.util.find_spec('open3d'); "
        "print(s.submodule_search_locations[0] if s else '')"
    )
    try:
        out = subprocess.run([str(python), "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError) as exc:
        raise SystemExit(f"{python}: cannot run it to find open3d ({exc})") from None
    if not out:
        raise SystemExit(f"{python}: open3d is not installed in that environment")
    script = Path(out) / "examples" / "reconstruction_system" / "run_system.py"
    if not script.is_file():
        raise SystemExit(f"{script}: not found (this open3d wheel does not ship the reconstruction system)")
    return script


def open3d_version(python: Path) -> str:
    """The open3d version installed in that environment (from its package metadata, without importing it)."""
    code = (
        "import importlib.metadata as m\n"
        "for name in ('open3d-cpu', 'open3d'):\n"
        "    try:\n"
        "        print(m.version(name)); break\n"
        "    except m.PackageNotFoundError:\n"
        "        pass\n"
    )
    try:
        out = subprocess.run([str(python), "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"
    return out or "?"


def run_system(
    python: Path, script: Path, config_path: Path, log: Path, threads: int, hide_opencv: Path | None = None
) -> tuple[int, float, float, dict[str, float]]:
    """``run_system.py --make --register --refine --integrate`` in the 0.19 environment.

    Returns (exit status, wall seconds, peak RSS MiB of that child, per-step seconds parsed from its summary).
    ``threads`` sets ``OMP_NUM_THREADS`` (Open3D's legacy odometry, ICP, RANSAC and integration are OpenMP).
    ``hide_opencv``: a folder put first on the child's ``PYTHONPATH`` holding a ``cv2`` package whose import
    fails, so the system runs as it does where OpenCV is not installed.
    """
    cmd = [str(python), "-u", str(script), "--config", str(config_path), *(f"--{s}" for s in STEPS)]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    if hide_opencv is not None:
        (hide_opencv / "cv2").mkdir(parents=True, exist_ok=True)
        (hide_opencv / "cv2" / "__init__.py").write_text('raise ImportError("OpenCV hidden by --without-opencv")\n')
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(hide_opencv), env.get("PYTHONPATH", "")) if p)
    start = time.perf_counter()
    with log.open("w") as handle:
        handle.write(f"OMP_NUM_THREADS={threads} " + " ".join(cmd) + "\n")
        handle.flush()
        proc = subprocess.Popen(cmd, stdout=handle, stderr=subprocess.STDOUT, cwd=script.parent, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    return os.waitstatus_to_exitcode(status), wall, usage.ru_maxrss / 1024.0, parse_step_seconds(log.read_text())


def parse_step_seconds(text: str) -> dict[str, float]:
    """Seconds per step from run_system.py's ``Elapsed time`` summary (``- Making fragments    0:01:02.5``)."""
    seconds = {}
    for step, label in STEP_LABELS.items():
        match = re.search(rf"- {label}\s+(?:(\d+) days?, )?(\d+):(\d+):(\d+(?:\.\d+)?)", text)
        if match:
            days, h, m, s = match.groups()
            seconds[step] = 86400 * int(days or 0) + 3600 * int(h) + 60 * int(m) + float(s)
    return seconds


# -------------------------------------------------------------------------------------------- read back


def read_system_trajectory(dataset: Path, timestamps: np.ndarray) -> Trajectory:
    """``scene/trajectory.log`` (camera-to-world in the scene frame, one pose per frame in frame order) with the
    sequence's timestamps; ValueError when it does not hold one pose per frame."""
    path = dataset / "scene" / "trajectory.log"
    poses = read_log(path).poses
    if len(poses) != len(timestamps):
        raise ValueError(f"{path}: {len(poses)} poses for {len(timestamps)} frames")
    return Trajectory(np.asarray(timestamps, dtype=np.float64), poses)


def run(
    sequence_path: Path, out: Path, python: Path, threads: int, keep_images: bool, without_opencv: bool = False
) -> dict[str, Any]:
    """Convert, run the system, read back; writes ``out/{trajectory.tum, mesh.ply, report.json}``.
    ``without_opencv``: as if OpenCV were not installed in the 0.19 environment (``run_system``)."""
    start = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    script = find_run_system(python)
    version = open3d_version(python)
    if version.startswith("0.20"):
        raise SystemExit(f"{python}: open3d {version}; its legacy ScalableTSDFVolume integrates nothing, use 0.19")
    sequence = open_sequence(sequence_path)
    dataset = out / "dataset"
    convert_start = time.perf_counter()
    layout = write_layout(sequence, dataset)
    convert_s = time.perf_counter() - convert_start
    config = system_config(dataset, Path(layout["path_intrinsic"]), f"recon benchmark: {sequence_path}")
    config_path = out / "config.json"
    atomic_write_text(config_path, json.dumps(config, indent=2) + "\n")
    log = out / "open3d_system.log"
    hide = out / "opencv_hidden" if without_opencv else None
    code, system_s, peak_mb, steps = run_system(python, script, config_path, log, threads, hide)
    text = log.read_text()
    report: dict[str, Any] = {
        "sequence": str(sequence_path),
        "frames": len(sequence),
        "open3d_python": str(python),
        "open3d_version": version,
        "run_system": str(script),
        "omp_num_threads": threads,
        "opencv_detected": "OpenCV is detected" in text,
        "exit_status": code,
        "convert_s": convert_s,
        "system_wall_s": system_s,
        "system_peak_rss_mb": peak_mb,
        "step_s": steps,
        "frames_per_second": len(sequence) / system_s if system_s > 0 else None,
        "fragments": len(list((dataset / "fragments").glob("fragment_[0-9]*.ply"))),
        "config": config,
    }
    if code == 0:
        trajectory = read_system_trajectory(dataset, sequence.timestamps)
        write_tum(out / "trajectory.tum", trajectory)
        shutil.copyfile(dataset / "scene" / "integrated.ply", out / "mesh.ply")
    if not keep_images:
        for folder in ("color", "depth"):
            shutil.rmtree(dataset / folder, ignore_errors=True)
    report["wall_s"] = time.perf_counter() - start
    atomic_write_text(out / "report.json", json.dumps(report, indent=2) + "\n")
    if code != 0:
        raise SystemExit(f"run_system.py exited with {code}; see {log}")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("sequence", type=Path, help="any recon-readable RGB-D sequence")
    parser.add_argument("--out", type=Path, required=True, help="folder for dataset/, mesh.ply, trajectory.tum, ...")
    parser.add_argument(
        "--open3d-python",
        type=Path,
        default=DEFAULT_OPEN3D_PYTHON,
        help=f"python of the open3d 0.19 environment (default {DEFAULT_OPEN3D_PYTHON})",
    )
    parser.add_argument("--threads", type=int, default=2, help="OMP_NUM_THREADS for the system (default 2)")
    parser.add_argument(
        "--keep-images", action="store_true", help="keep the converted color/ and depth/ PNGs (default: delete)"
    )
    parser.add_argument(
        "--without-opencv",
        action="store_true",
        help="run the system as where OpenCV is not installed (faster; no ORB + 5-point initialisation)",
    )
    args = parser.parse_args(argv)
    report = run(
        args.sequence.resolve(),
        args.out.resolve(),
        args.open3d_python,
        args.threads,
        args.keep_images,
        args.without_opencv,
    )
    print(
        f"open3d {report['open3d_version']} reconstruction system: {report['frames']} frames in "
        f"{report['system_wall_s']:.1f} s ({report['fragments']} fragments), peak {report['system_peak_rss_mb']:.0f} "
        f"MiB -> {args.out}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
