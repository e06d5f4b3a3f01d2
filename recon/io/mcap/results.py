"""Writing a run's results as one MCAP of Foxglove (protobuf) messages, to open in Foxglove and scrub.

Topics (``RESULT_TOPICS``), all in the ``world`` frame of the estimate (the first keyframe's camera):

- ``/tf``: ``foxglove.FrameTransform`` ``world`` -> ``camera`` (``T_world_cam``) at every estimated pose's
  time; the MCAP message ``sequence`` is the pose's frame id.
- ``/trajectory/estimate`` and ``/trajectory/ground_truth``: ``foxglove.PosesInFrame``, the whole
  trajectory in one message at the first timestamp (ground truth only when given; the caller aligns it).
- ``/camera/color``: ``foxglove.CompressedImage`` (jpeg, frame ``camera``) of every ``image_every``-th frame,
  each with a ``foxglove.CameraCalibration`` on ``/camera/calibration`` at the same time (when intrinsics
  are given); ``/camera/depth``: ``foxglove.RawImage`` 16UC1 millimetres when ``depth=True``.
- ``/mesh``: ``foxglove.SceneUpdate`` with one entity holding a ``TriangleListPrimitive`` (indexed
  vertices, per-vertex colours) at the first timestamp; a mesh with more than ``max_triangles`` triangles
  is written instead as a ``foxglove.PointCloud`` of its coloured vertices (x, y, z float32, rgba uint8).

Log times are nanoseconds from the trajectory's float seconds (``split_seconds``), messages in time order.
Frames are encoded one at a time as they are pulled from the iterable (memory stays bounded); the file is
written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from recon.errors import ReconError
from recon.geometry import matrix_to_quaternion
from recon.io.formats.atomic import atomic_path
from recon.io.mcap.messages import split_seconds
from recon.io.mcap.write import WORLD_FRAME, checked_times, chunk_compression, depth_to_millimetres
from recon.types import Intrinsics, Trajectory

__all__ = [
    "CALIBRATION_TOPIC",
    "CAMERA_FRAME",
    "COLOR_TOPIC",
    "DEPTH_TOPIC",
    "ESTIMATE_TOPIC",
    "GROUND_TRUTH_TOPIC",
    "MAX_TRIANGLES",
    "MESH_TOPIC",
    "TF_TOPIC",
    "FrameImages",
    "MeshInput",
    "write_results_mcap",
]

logger = logging.getLogger(__name__)

TF_TOPIC = "/tf"
ESTIMATE_TOPIC = "/trajectory/estimate"
GROUND_TRUTH_TOPIC = "/trajectory/ground_truth"
COLOR_TOPIC = "/camera/color"
DEPTH_TOPIC = "/camera/depth"
CALIBRATION_TOPIC = "/camera/calibration"
MESH_TOPIC = "/mesh"
CAMERA_FRAME = "camera"
MAX_TRIANGLES = 1_000_000
"""Meshes with more triangles are written as a point cloud of their vertices: a TriangleListPrimitive costs
about 67 bytes per vertex plus 4 per index (400 K triangles: 18 MB, built in 0.5 s on the 2-core machine),
so 1 M triangles make a message of about 45 MB."""
JPEG_QUALITY = 90
METADATA_NAME = "recon_results"
"""The metadata record: frames, whether ground truth and mesh are present, image_every, the source."""

FrameImages = tuple[float, np.ndarray, np.ndarray]
"""(timestamp s, colour (H, W, 3) uint8 RGB, depth (H, W) float32 metres, 0 = invalid)."""
MeshInput = tuple[np.ndarray, np.ndarray, np.ndarray | None]
"""(vertices (V, 3) metres in world, triangles (F, 3) vertex indices, colours (V, 3) RGB in [0, 1] or None)."""


def write_results_mcap(
    path: str | os.PathLike,
    *,
    estimate: Trajectory,
    ground_truth: Trajectory | None = None,
    frames: Iterable[FrameImages] | None = None,
    intrinsics: Intrinsics | None = None,
    mesh: MeshInput | None = None,
    frame_ids: np.ndarray | None = None,
    image_every: int = 1,
    depth: bool = False,
    max_triangles: int = MAX_TRIANGLES,
    metadata: dict[str, str] | None = None,
) -> Path:
    """Write the results MCAP (see the module docstring) atomically; returns ``path``.

    estimate: (N) ``T_world_cam`` poses, times strictly increasing and >= 0. ground_truth: poses already in
    the estimate's world frame, or None. frames: (timestamp, colour, depth) in time order, pulled lazily;
    every ``image_every``-th one is written (the first included). frame_ids: (N,) ids of the estimate's
    poses (default 0..N-1). depth: also write the depth images. max_triangles: above it the mesh becomes a
    point cloud. metadata: extra entries for the ``recon_results`` metadata record.
    Raises ReconError without the mcap extra, ValueError for an empty estimate, negative or non-increasing
    times, or ``image_every`` < 1.
    """
    try:
        from mcap_protobuf.writer import Writer
    except ImportError:
        raise ReconError("writing an MCAP of results needs the mcap extra: pip install 'recon[mcap]'") from None

    path = Path(path)
    times = checked_times(estimate.timestamps, "estimate")
    if image_every < 1:
        raise ValueError(f"image_every must be >= 1, got {image_every}")
    ids = np.arange(len(times)) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    if len(ids) != len(times):
        raise ValueError(f"{len(ids)} frame ids for {len(times)} poses")
    pending = _every(iter(frames), image_every) if frames is not None else iter(())
    first_frame = next(pending, None)
    start = _ns(min(times[0], first_frame[0])) if first_frame is not None else _ns(times[0])
    counts: dict[str, int] = {}
    with atomic_path(path) as temp, open(temp, "wb") as stream:
        writer = Writer(stream, compression=chunk_compression())

        def write(topic: str, message: Any, log_time: int, sequence: int = 0) -> None:
            writer.write_message(topic, message, log_time=log_time, publish_time=log_time, sequence=sequence)
            counts[topic] = counts.get(topic, 0) + 1

        writer.add_metadata(METADATA_NAME, _metadata(ground_truth, mesh, image_every, metadata))
        write(ESTIMATE_TOPIC, _poses_in_frame(estimate, start), start)
        if ground_truth is not None and len(ground_truth):
            write(GROUND_TRUTH_TOPIC, _poses_in_frame(ground_truth, start), start)
        if mesh is not None:
            topic_message = _mesh_message(mesh, start, max_triangles)
            write(MESH_TOPIC, topic_message, start)
        calibration = _calibration(intrinsics) if intrinsics is not None else None
        k = 0
        frame = first_frame
        while frame is not None:
            t = float(frame[0])
            while k < len(times) and times[k] <= t:
                write(TF_TOPIC, _frame_transform(times[k], estimate.poses[k]), _ns(times[k]), int(ids[k]))
                k += 1
            _write_frame(write, frame, calibration, depth)
            frame = next(pending, None)
        for j in range(k, len(times)):
            write(TF_TOPIC, _frame_transform(times[j], estimate.poses[j]), _ns(times[j]), int(ids[j]))
        writer.finish()
        stream.flush()
        os.fsync(stream.fileno())
    logger.info("wrote %s: %s", path, ", ".join(f"{t} {n}" for t, n in sorted(counts.items())))
    return path


# ---------------------------------------------------------------------------------------------- frames


def _every(frames: Iterator[FrameImages], step: int) -> Iterator[FrameImages]:
    """Every ``step``-th item of ``frames`` (the first included), without touching the others' arrays."""
    for i, frame in enumerate(frames):
        if i % step == 0:
            yield frame


def _write_frame(write: Any, frame: FrameImages, calibration: Any | None, depth: bool) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    t, color, depth_m = frame
    ns = _ns(float(t))
    stamp = _timestamp(ns)
    if calibration is not None:
        calibration.timestamp.CopyFrom(stamp)
        write(CALIBRATION_TOPIC, calibration, ns)
    write(COLOR_TOPIC, CompressedImage(timestamp=stamp, frame_id=CAMERA_FRAME, format="jpeg", data=_jpeg(color)), ns)
    if depth:
        write(DEPTH_TOPIC, _depth_image(depth_m, stamp), ns)


def _jpeg(color: np.ndarray) -> bytes:
    """JPEG bytes of an (H, W, 3) uint8 RGB image."""
    bgr = cv2.cvtColor(np.ascontiguousarray(color, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    ok, data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("cannot encode a colour image as JPEG")
    return data.tobytes()


def _depth_image(depth_m: np.ndarray, stamp: Any) -> Any:
    """``foxglove.RawImage`` 16UC1 millimetres of (H, W) float32 metres (out of range: 0)."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    millimetres, _ = depth_to_millimetres(depth_m)
    height, width = millimetres.shape
    return RawImage(
        timestamp=stamp,
        frame_id=CAMERA_FRAME,
        width=width,
        height=height,
        encoding="16UC1",
        step=2 * width,
        data=millimetres.astype("<u2").tobytes(),
    )


def _calibration(intrinsics: Intrinsics) -> Any:
    """``foxglove.CameraCalibration`` (K, P, R, D; no timestamp yet) of pinhole intrinsics."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    fx, fy, cx, cy = (float(v) for v in (intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy))
    distortion = [float(d) for d in intrinsics.distortion or ()]
    return CameraCalibration(
        frame_id=CAMERA_FRAME,
        width=int(intrinsics.width),
        height=int(intrinsics.height),
        distortion_model="rational_polynomial" if len(distortion) > 5 else "plumb_bob",
        D=distortion,
        K=[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
    )


# ----------------------------------------------------------------------------------------------- poses


def _frame_transform(t: float, T_world_cam: np.ndarray) -> Any:
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    message = FrameTransform(timestamp=_timestamp(_ns(t)), parent_frame_id=WORLD_FRAME, child_frame_id=CAMERA_FRAME)
    _set_pose(message.translation, message.rotation, T_world_cam)
    return message


def _poses_in_frame(trajectory: Trajectory, start_ns: int) -> Any:
    """``foxglove.PosesInFrame`` of every pose of ``trajectory`` in ``world``, stamped ``start_ns``."""
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame

    message = PosesInFrame(timestamp=_timestamp(start_ns), frame_id=WORLD_FRAME)
    for T in trajectory.poses:
        pose = message.poses.add()
        _set_pose(pose.position, pose.orientation, T)
    return message


def _set_pose(translation: Any, rotation: Any, T: np.ndarray) -> None:
    """Fill a foxglove Vector3/Point3 and Quaternion from a (4, 4) pose."""
    translation.x, translation.y, translation.z = (float(v) for v in T[:3, 3])
    rotation.x, rotation.y, rotation.z, rotation.w = (float(v) for v in matrix_to_quaternion(T[:3, :3]))


# ------------------------------------------------------------------------------------------------ mesh


def _mesh_message(mesh: MeshInput, start_ns: int, max_triangles: int) -> Any:
    """``foxglove.SceneUpdate`` with a TriangleListPrimitive, or a ``foxglove.PointCloud`` for a huge mesh."""
    vertices, triangles, colors = mesh
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    triangles = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    rgba = np.ones((len(vertices), 4))
    if colors is not None:
        rgba[:, :3] = np.clip(np.asarray(colors, dtype=np.float64).reshape(-1, 3), 0.0, 1.0)
    if len(triangles) > max_triangles:
        logger.warning(
            "mesh has %d triangles (> %d): written to %s as a point cloud of its %d vertices",
            len(triangles),
            max_triangles,
            MESH_TOPIC,
            len(vertices),
        )
        return _point_cloud(vertices, rgba, start_ns)
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    update = SceneUpdate()
    entity = update.entities.add()
    entity.timestamp.CopyFrom(_timestamp(start_ns))
    entity.frame_id, entity.id = WORLD_FRAME, "mesh"
    primitive = entity.triangles.add()
    primitive.pose.orientation.w = 1.0
    for x, y, z in vertices.tolist():
        point = primitive.points.add()
        point.x, point.y, point.z = x, y, z
    for r, g, b, a in rgba.tolist():
        color = primitive.colors.add()
        color.r, color.g, color.b, color.a = r, g, b, a
    primitive.indices.extend(triangles.reshape(-1).tolist())
    return update


def _point_cloud(vertices: np.ndarray, rgba: np.ndarray, start_ns: int) -> Any:
    """``foxglove.PointCloud``: x, y, z float32 (offsets 0, 4, 8) and red, green, blue, alpha uint8 (12-15)."""
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    record = np.dtype([("xyz", "<f4", 3), ("rgba", "u1", 4)])
    data = np.empty(len(vertices), dtype=record)
    data["xyz"] = vertices
    data["rgba"] = np.round(rgba * 255.0).astype(np.uint8)
    f32, u8 = PackedElementField.FLOAT32, PackedElementField.UINT8
    fields = [PackedElementField(name=n, offset=4 * k, type=f32) for k, n in enumerate("xyz")]
    fields += [
        PackedElementField(name=n, offset=12 + k, type=u8) for k, n in enumerate(("red", "green", "blue", "alpha"))
    ]
    cloud = PointCloud(timestamp=_timestamp(start_ns), frame_id=WORLD_FRAME, point_stride=16, fields=fields)
    cloud.pose.orientation.w = 1.0
    cloud.data = data.tobytes()
    return cloud


# --------------------------------------------------------------------------------------------- helpers


def _ns(t: float) -> int:
    """Nanoseconds of a time in float seconds (via ``split_seconds``, as ``recon convert`` stamps)."""
    sec, nanosec = split_seconds(float(t))
    if sec < 0:
        raise ValueError(f"time {t} s is negative; MCAP log times are unsigned")
    return sec * 1_000_000_000 + nanosec


def _timestamp(ns: int) -> Any:
    from google.protobuf.timestamp_pb2 import Timestamp

    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _metadata(
    ground_truth: Trajectory | None, mesh: MeshInput | None, image_every: int, extra: dict[str, str] | None
) -> dict[str, str]:
    return {
        "world_frame": WORLD_FRAME,
        "camera_frame": CAMERA_FRAME,
        "ground_truth": "yes" if ground_truth is not None and len(ground_truth) else "no",
        "mesh": "yes" if mesh is not None else "no",
        "image_every": str(image_every),
        **{str(k): str(v) for k, v in (extra or {}).items()},
    }
