"""Benchmark: read a long MCAP recording through recon's reader in bounded memory; compare with TUM.

Writes a synthetic 640x480 recording (default 2,000 frames, 30 Hz) the way RGB-D drivers record them:
``sensor_msgs/msg/CompressedImage`` JPEG colour, ``compressedDepth`` PNG depth (16UC1, mm), CameraInfo and
TF per frame. Then, each in a fresh Python process so that peak memory is its own:

1. ``index``: the first open (one pass over the file, index written to the cache);
2. ``read mcap``: open again (cached index) and decode every frame in order;
3. ``convert``: ``recon.io.convert.convert_sequence`` of the MCAP sequence to a TUM folder (the baseline);
4. ``read tum``: open that TUM folder and decode every frame.

Peak memory is the process's peak RSS (VmHWM, reset after the imports) minus its RSS just before opening.
Usage: ``python pipelines/mcap/bench_read.py [--frames 2000] [--workdir DIR] [--keep]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

WIDTH, HEIGHT = 640, 480
FX = FY = 525.0
T0 = 1_700_000_000 * 10**9
PERIOD = 33_333_333


# ------------------------------------------------------------------------------------------- recording


def synthetic_frames(n: int, seed: int = 0):
    """Yield n (colour (H, W, 3) uint8 RGB, depth (H, W) uint16 mm) frames: a textured wall drifting past."""
    rng = np.random.default_rng(seed)
    coarse = cv2.resize(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (2 * WIDTH, 2 * HEIGHT))
    texture = np.clip(coarse.astype(np.int16) + rng.integers(-12, 13, coarse.shape), 0, 255).astype(np.uint8)
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH]
    for k in range(n):
        dx, dy = (3 * k) % WIDTH, (2 * k) % HEIGHT
        color = np.ascontiguousarray(texture[dy : dy + HEIGHT, dx : dx + WIDTH])
        depth = 1500 + 400 * np.sin((x + 4 * k) / 90.0) + 300 * np.cos((y - 2 * k) / 70.0) + 0.3 * x
        depth_mm = depth.astype(np.uint16)
        depth_mm[:8] = 0  # an invalid band, as real sensors have
        yield color, depth_mm


def write_recording(path: Path, n: int) -> None:
    """The benchmark recording: JPEG colour, compressedDepth PNG depth, CameraInfo, TF, one frame at a time."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    names = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage")
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.NONE)  # JPEG / PNG do not compress further
        image, info, tf = (writer.register_msgdef(t, store.generate_msgdef(t, ros_version=2)[0]) for t in names)
        writer.add_metadata("recon", {"pose_frame": "camera_color_optical_frame", "world_frame": "world"})
        camera = {
            "height": HEIGHT,
            "width": WIDTH,
            "distortion_model": "plumb_bob",
            "d": [],
            "k": [FX, 0, WIDTH / 2 - 0.5, 0, FY, HEIGHT / 2 - 0.5, 0, 0, 1],
        }
        for k, (color, depth) in enumerate(synthetic_frames(n)):
            ns = T0 + k * PERIOD
            header = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "camera_color_optical_frame"}
            pose = {"translation": {"x": 0.002 * k, "y": 0.0, "z": 0.0}, "rotation": {"w": 1.0}}
            stamped = {
                "header": {**header, "frame_id": "world"},
                "child_frame_id": header["frame_id"],
                "transform": pose,
            }
            writer.write_message("/tf", tf, {"transforms": [stamped]}, log_time=ns)
            writer.write_message("/camera/color/camera_info", info, {**camera, "header": header}, log_time=ns)
            jpeg = cv2.imencode(".jpg", cv2.cvtColor(color, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])[1]
            writer.write_message(
                "/camera/color/image_raw/compressed",
                image,
                {"header": header, "format": "rgb8; jpeg compressed bgr8", "data": jpeg.tobytes()},
                log_time=ns,
            )
            png = b"\x00" * 12 + cv2.imencode(".png", depth, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()
            writer.write_message(
                "/camera/aligned_depth_to_color/image_raw/compressedDepth",
                image,
                {"header": header, "format": "16UC1; compressedDepth png", "data": png},
                log_time=ns,
            )
        writer.finish()


# ------------------------------------------------------------------------------------------ measurements


def rss_mb() -> float:
    """Current resident set size in MiB (Linux /proc)."""
    return _status_kib("VmRSS") / 1024


def reset_peak() -> None:
    """Reset the kernel's peak-RSS mark (VmHWM) to the current RSS, so imports' transient peaks do not count."""
    with open("/proc/self/clear_refs", "w") as stream:
        stream.write("5")


def peak_mb() -> float:
    """Peak resident set size since ``reset_peak``, MiB."""
    return _status_kib("VmHWM") / 1024


def _status_kib(key: str) -> int:
    with open("/proc/self/status") as stream:
        for line in stream:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise KeyError(key)


def child(task: dict[str, Any]) -> dict[str, Any]:
    """One measurement in this (fresh) process; returns seconds, frames and memory."""
    import mcap.reader  # noqa: F401  (imports count as the pipeline's own memory, not the reading)
    import mcap_ros2.decoder  # noqa: F401

    from recon.io import open_sequence
    from recon.io.convert import convert_sequence

    reset_peak()
    baseline = rss_mb()
    start = time.perf_counter()
    sequence = open_sequence(task["path"], **task.get("options", {}))
    opened = time.perf_counter()
    out: dict[str, Any] = {"frames": len(sequence), "open_s": opened - start, "baseline_mb": baseline}
    if task["kind"] == "convert":
        convert_sequence(sequence, Path(task["dst"]), "tum")
    elif task["kind"] == "read":
        checksum = 0
        for i in range(len(sequence)):
            color, depth = sequence.load(i)
            checksum += int(color[240, 320, 0]) + int(depth[240, 320] * 1000)
        out["checksum"] = checksum
    out["seconds"] = time.perf_counter() - opened
    out["peak_extra_mb"] = peak_mb() - baseline
    return out


def measure(task: dict[str, Any]) -> dict[str, Any]:
    """Run ``child(task)`` in a fresh interpreter and return its result."""
    done = subprocess.run(
        [sys.executable, __file__, "--child", json.dumps(task)], capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        raise SystemExit(f"{task['kind']} {task['path']} failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


# -------------------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=2000)
    parser.add_argument("--workdir", type=Path, help="where to write (default: a temporary folder, removed)")
    parser.add_argument("--keep", action="store_true", help="keep the recording and the TUM folder")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(json.loads(args.child))))
        return 0

    work = args.workdir or Path(tempfile.mkdtemp(prefix="recon-mcap-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    recording, tum, index_dir = work / "synthetic.mcap", work / "tum", work / "index"
    for stale in (tum, index_dir):
        shutil.rmtree(stale, ignore_errors=True)
    try:
        start = time.perf_counter()
        write_recording(recording, args.frames)
        written = time.perf_counter() - start
        options = {"index_dir": str(index_dir)}
        rows = {
            "index (first open)": measure({"kind": "open", "path": str(recording), "options": options}),
            "read mcap": measure({"kind": "read", "path": str(recording), "options": options}),
            "convert mcap -> tum": measure(
                {"kind": "convert", "path": str(recording), "options": options, "dst": str(tum)}
            ),
            "read tum (baseline)": measure({"kind": "read", "path": str(tum)}),
        }
        report(args.frames, recording, tum, index_dir, written, rows)
        if rows["read mcap"]["checksum"] != rows["read tum (baseline)"]["checksum"]:
            print("MISMATCH: the MCAP and TUM frames differ")
            return 1
    finally:
        if not args.keep and args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    return 0


def report(frames: int, recording: Path, tum: Path, index_dir: Path, written: float, rows: dict) -> None:
    size_mb = recording.stat().st_size / 2**20
    tum_mb = sum(p.stat().st_size for p in tum.rglob("*") if p.is_file()) / 2**20
    index_kb = sum(p.stat().st_size for p in index_dir.glob("*")) / 1024
    decoded_gb = frames * WIDTH * HEIGHT * (3 + 4) / 2**30
    print(
        f"{frames} frames {WIDTH}x{HEIGHT}: MCAP {size_mb:.0f} MiB (written in {written:.1f} s), "
        f"index {index_kb:.0f} KiB, TUM folder {tum_mb:.0f} MiB; all frames decoded would be {decoded_gb:.1f} GiB"
    )
    print(f"{'step':<22} {'open s':>7} {'work s':>7} {'frames/s':>9} {'peak RSS beyond baseline':>25}")
    for name, row in rows.items():
        rate = f"{row['frames'] / row['seconds']:.1f}" if name.startswith("read") or name.startswith("convert") else "-"
        print(f"{name:<22} {row['open_s']:>7.2f} {row['seconds']:>7.2f} {rate:>9} {row['peak_extra_mb']:>20.0f} MiB")


if __name__ == "__main__":
    raise SystemExit(main())
