"""Writing a sequence as an MCAP of ROS 2 messages (replays in ``ros2 bag play`` and Foxglove).

Per frame, at the frame's timestamp (header stamp and log time): ``/camera/color/image_raw``
(``sensor_msgs/msg/Image`` rgb8), ``/camera/depth/image_raw`` (``sensor_msgs/msg/Image`` 16UC1 in
millimetres, registered to colour), ``/camera/color/camera_info`` (``sensor_msgs/msg/CameraInfo``) and,
for frames with a ground-truth pose, ``/tf`` (``tf2_msgs/msg/TFMessage``: ``world`` ->
``camera_color_optical_frame``, i.e. ``T_world_cam``). A ``recon`` metadata record names the topics and
frames, so ``recon.io.mcap.reader`` reads the poses back without options.

Depth as 16UC1 millimetres is lossless for depth on a 1 mm grid (7-Scenes, SUN3D, ScanNet, most
sensors); finer depth (TUM's 0.2 mm steps) is rounded to the nearest millimetre (error <= 0.5 mm).
Depth beyond 65.535 m, negative or non-finite is written as 0 (invalid). Message definitions come from
rosbags' ROS 2 Humble type store, so no ROS installation is needed.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from recon.geometry import matrix_to_quaternion
from recon.io.formats.atomic import atomic_path
from recon.io.mcap.messages import split_seconds
from recon.types import Intrinsics, Sequence

logger = logging.getLogger(__name__)

COLOR_TOPIC = "/camera/color/image_raw"
DEPTH_TOPIC = "/camera/depth/image_raw"
CAMERA_INFO_TOPIC = "/camera/color/camera_info"
TF_TOPIC = "/tf"
CAMERA_FRAME = "camera_color_optical_frame"
WORLD_FRAME = "world"
_IMAGE, _CAMERA_INFO, _TF = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo", "tf2_msgs/msg/TFMessage"


def write_mcap(sequence: Sequence, path: Path) -> Path:
    """Write ``sequence`` to the MCAP file ``path`` atomically, one frame in memory at a time; returns ``path``.

    Raises ValueError for timestamps that are negative or not strictly increasing.
    """
    from mcap_ros2.writer import Writer

    path = Path(path)
    timestamps = checked_times(sequence.timestamps, "frames")
    poses = _poses_by_frame(sequence)
    with atomic_path(path) as temp, open(temp, "wb") as stream:
        writer = Writer(stream, compression=chunk_compression())
        schemas = _register_schemas(writer)
        writer.add_metadata("recon", _metadata(sequence))
        info = _camera_info(sequence.intrinsics)
        invalid = 0
        for i, t in enumerate(timestamps):
            color, depth = sequence.load(i)
            sec, nanosec = split_seconds(float(t))
            log_time = sec * 1_000_000_000 + nanosec
            header = {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": CAMERA_FRAME}
            if i in poses:
                writer.write_message(TF_TOPIC, schemas[_TF], _tf_message(poses[i], header), log_time=log_time)
            writer.write_message(
                CAMERA_INFO_TOPIC, schemas[_CAMERA_INFO], {**info, "header": header}, log_time=log_time
            )
            writer.write_message(COLOR_TOPIC, schemas[_IMAGE], _color_message(color, header), log_time=log_time)
            millimetres, bad = depth_to_millimetres(depth)
            invalid += bad
            writer.write_message(DEPTH_TOPIC, schemas[_IMAGE], _depth_message(millimetres, header), log_time=log_time)
        writer.finish()
        stream.flush()
        os.fsync(stream.fileno())
    if invalid:
        logger.warning("%s: %d depth pixels outside 0-65.535 m written as invalid", path, invalid)
    logger.info("wrote %d frames to %s", len(timestamps), path)
    return path


def depth_to_millimetres(depth: np.ndarray) -> tuple[np.ndarray, int]:
    """((H, W) uint16 millimetres, number of pixels made invalid) from (H, W) float metres, 0 = invalid."""
    raw = np.asarray(depth, dtype=np.float64) * 1000.0
    bad = ~np.isfinite(raw) | (raw < 0) | (raw > 65535.4)
    raw = np.round(np.where(bad, 0.0, raw))
    return raw.astype(np.uint16), int(bad.sum())


def chunk_compression() -> Any:
    from mcap.writer import CompressionType

    try:
        import lz4.frame  # noqa: F401
    except ImportError:
        return CompressionType.NONE
    return CompressionType.LZ4


def _register_schemas(writer: Any) -> dict[str, Any]:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    return {
        name: writer.register_msgdef(name, store.generate_msgdef(name, ros_version=2)[0])
        for name in (_IMAGE, _CAMERA_INFO, _TF)
    }


def _metadata(sequence: Sequence) -> dict[str, str]:
    return {
        "pose_frame": CAMERA_FRAME,
        "world_frame": WORLD_FRAME,
        "color_topic": COLOR_TOPIC,
        "depth_topic": DEPTH_TOPIC,
        "camera_info_topic": CAMERA_INFO_TOPIC,
        "source": sequence.source,
        "name": sequence.name,
    }


def _poses_by_frame(sequence: Sequence) -> dict[int, np.ndarray]:
    """Frame index -> (4, 4) ground-truth ``T_world_cam``."""
    if sequence.ground_truth is None or sequence.ground_truth_index is None:
        return {}
    return {int(i): T for i, T in zip(sequence.ground_truth_index, sequence.ground_truth.poses, strict=True)}


def _camera_info(intrinsics: Intrinsics) -> dict[str, Any]:
    """CameraInfo fields (all but the header) for undistorted-or-OpenCV-distorted pinhole intrinsics."""
    fx, fy, cx, cy = (float(v) for v in (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy))
    distortion = [float(d) for d in intrinsics.distortion or ()]
    return {
        "height": int(intrinsics.height),
        "width": int(intrinsics.width),
        "distortion_model": "rational_polynomial" if len(distortion) > 5 else "plumb_bob",
        "d": distortion,
        "k": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "r": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "p": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "binning_x": 0,
        "binning_y": 0,
        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
    }


def _color_message(color: np.ndarray, header: dict[str, Any]) -> dict[str, Any]:
    color = np.ascontiguousarray(color, dtype=np.uint8)
    height, width = color.shape[:2]
    return {
        "header": header,
        "height": height,
        "width": width,
        "encoding": "rgb8",
        "is_bigendian": 0,
        "step": 3 * width,
        "data": color.tobytes(),
    }


def _depth_message(millimetres: np.ndarray, header: dict[str, Any]) -> dict[str, Any]:
    height, width = millimetres.shape
    return {
        "header": header,
        "height": height,
        "width": width,
        "encoding": "16UC1",
        "is_bigendian": 0,
        "step": 2 * width,
        "data": millimetres.astype("<u2").tobytes(),
    }


def _tf_message(T_world_cam: np.ndarray, header: dict[str, Any]) -> dict[str, Any]:
    t = T_world_cam[:3, 3]
    q = matrix_to_quaternion(T_world_cam[:3, :3])
    transform = {
        "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
        "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
    }
    stamped = {"header": {**header, "frame_id": WORLD_FRAME}, "child_frame_id": CAMERA_FRAME, "transform": transform}
    return {"transforms": [stamped]}


def checked_times(timestamps: np.ndarray, what: str) -> np.ndarray:
    """(N,) float64 seconds, checked: MCAP log times are unsigned nanoseconds, and messages go in time order.

    Raises ValueError for no timestamps, or ones that are not finite, negative or not strictly increasing.
    """
    times = np.asarray(timestamps, dtype=np.float64)
    if len(times) == 0:
        raise ValueError(f"no {what} to write")
    if not np.isfinite(times).all() or times[0] < 0 or np.any(np.diff(times) <= 0):
        raise ValueError(f"{what} timestamps must be finite, non-negative and strictly increasing")
    return times
