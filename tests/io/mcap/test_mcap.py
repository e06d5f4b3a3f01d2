"""MCAP input and conversion: every message kind written as a fixture and read back, bad input, the index.

Fixtures are written without ROS: ROS 2 messages are serialised by rosbags' type store (so the reader's
mcap_ros2 decoding is checked against an independent encoder), Foxglove messages with
foxglove-schemas-protobuf or as JSON.
"""

from __future__ import annotations

import base64
import json
import logging
import pickle
import struct
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import rosbags.typesys as rosbags_typesys
from mcap.writer import CompressionType, Writer  # noqa: E402

import recon.io.mcap.cache as mcap_cache  # noqa: E402
from recon.errors import ConfigError, InputError  # noqa: E402
from recon.geometry import make_pose, so3_exp  # noqa: E402
from recon.io import FORMATS, detect_format, open_sequence  # noqa: E402
from recon.io.convert import convert_sequence, output_format  # noqa: E402
from recon.io.mcap.write import depth_to_millimetres  # noqa: E402
from recon.types import Intrinsics  # noqa: E402

STORE = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_HUMBLE)
T = STORE.types
W, H = 32, 24
K = (30.0, 0.0, 15.5, 0.0, 31.0, 11.5, 0.0, 0.0, 1.0)
T0 = 1_700_000_000 * 10**9
"""First stamp (ns): a Unix time, as real recordings have."""
DT = 33_333_333
"""Frame period (ns), 30 Hz."""


# --------------------------------------------------------------------------------------------- fixtures


def colors(n: int, seed: int = 0) -> np.ndarray:
    """(n, H, W, 3) uint8 RGB noise."""
    return np.random.default_rng(seed).integers(0, 256, (n, H, W, 3), dtype=np.uint8)


def smooth_colors(n: int) -> np.ndarray:
    """(n, H, W, 3) uint8 RGB gradients (survive JPEG nearly unchanged)."""
    y, x = np.mgrid[0:H, 0:W]
    return np.stack([np.stack([x * 7 + k, y * 9 + 2 * k, (x + y) * 4 + 3 * k], -1) for k in range(n)]).astype(np.uint8)


def depths_mm(n: int, seed: int = 1) -> np.ndarray:
    """(n, H, W) uint16 millimetres, 500-4000, a few invalid (0) pixels."""
    depth = np.random.default_rng(seed).integers(500, 4000, (n, H, W)).astype(np.uint16)
    depth[:, 0, :3] = 0
    return depth


def stamp(k: int, offset: int = 0) -> int:
    return T0 + k * DT + offset


class Bag:
    """A small MCAP writer for fixtures (public mcap API): ROS 2 messages via rosbags, JSON, protobuf, bytes."""

    def __init__(self, path: Path, compression: CompressionType = CompressionType.LZ4, chunked: bool = True) -> None:
        self.path = path
        self.stream = open(path, "wb")  # noqa: SIM115 (closed in close())
        self.writer = Writer(self.stream, compression=compression, use_chunking=chunked)
        self.writer.start(profile="ros2", library="recon-tests")
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}

    def _channel(self, topic: str, schema: str, encoding: str, data: bytes, message_encoding: str) -> int:
        if topic not in self.channels:
            if schema not in self.schemas:
                self.schemas[schema] = self.writer.register_schema(schema, encoding, data)
            self.channels[topic] = self.writer.register_channel(topic, message_encoding, self.schemas[schema])
        return self.channels[topic]

    def ros(self, topic: str, typename: str, message: Any, log_time: int) -> None:
        """A ROS 2 message serialised to CDR by rosbags."""
        self.raw(topic, typename, bytes(STORE.serialize_cdr(message, typename)), log_time)

    def raw(self, topic: str, typename: str, payload: bytes, log_time: int) -> None:
        """Payload bytes on a ROS 2 topic of ``typename`` (for corrupt messages)."""
        text = STORE.generate_msgdef(typename, ros_version=2)[0].encode()
        channel = self._channel(topic, typename, "ros2msg", text, "cdr")
        self.writer.add_message(channel, log_time=log_time, data=payload, publish_time=log_time)

    def json(self, topic: str, schema: str, message: dict[str, Any], log_time: int) -> None:
        channel = self._channel(topic, schema, "jsonschema", b'{"type": "object"}', "json")
        self.writer.add_message(channel, log_time=log_time, data=json.dumps(message).encode(), publish_time=log_time)

    def proto(self, topic: str, message: Any, log_time: int) -> None:
        from mcap_protobuf.schema import build_file_descriptor_set

        name = type(message).DESCRIPTOR.full_name
        data = build_file_descriptor_set(type(message)).SerializeToString()
        channel = self._channel(topic, name, "protobuf", data, "protobuf")
        self.writer.add_message(channel, log_time=log_time, data=message.SerializeToString(), publish_time=log_time)

    def close(self) -> Path:
        self.writer.finish()
        self.stream.close()
        return self.path


@contextmanager
def bag(path: Path, **kwargs: Any) -> Iterator[Bag]:
    writer = Bag(path, **kwargs)
    yield writer
    writer.close()


def header(ns: int, frame: str = "camera") -> Any:
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame
    )


def ros_image(ns: int, encoding: str, pixels: np.ndarray, step: int | None = None, big_endian: bool = False) -> Any:
    """sensor_msgs/Image of (H, W[, C]) ``pixels`` (rows padded to ``step`` bytes if given)."""
    h, w = pixels.shape[:2]
    rows = pixels.astype(pixels.dtype.newbyteorder(">" if big_endian else "<")).reshape(h, -1).view(np.uint8)
    step = step or rows.shape[1]
    padded = np.zeros((h, step), np.uint8)
    padded[:, : rows.shape[1]] = rows
    return T["sensor_msgs/msg/Image"](
        header=header(ns),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=int(big_endian),
        step=step,
        data=padded.reshape(-1),
    )


def ros_compressed(ns: int, fmt: str, data: bytes) -> Any:
    return T["sensor_msgs/msg/CompressedImage"](
        header=header(ns), format=fmt, data=np.frombuffer(data, np.uint8).copy()
    )


def ros_camera_info(ns: int, D: tuple[float, ...] = (), model: str = "plumb_bob", k: tuple[float, ...] = K) -> Any:
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return T["sensor_msgs/msg/CameraInfo"](
        header=header(ns),
        height=H,
        width=W,
        distortion_model=model,
        d=np.array(D, dtype=np.float64),
        k=np.array(k, dtype=np.float64),
        r=np.eye(3).reshape(-1),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def ros_tf(ns: int, parent: str, child: str, pose: np.ndarray) -> Any:
    from recon.geometry import matrix_to_quaternion

    q = matrix_to_quaternion(pose[:3, :3])
    transform = T["geometry_msgs/msg/Transform"](
        translation=T["geometry_msgs/msg/Vector3"](x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]),
        rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
    )
    stamped = T["geometry_msgs/msg/TransformStamped"](
        header=header(ns, parent), child_frame_id=child, transform=transform
    )
    return T["tf2_msgs/msg/TFMessage"](transforms=[stamped])


def encode(suffix: str, image: np.ndarray) -> bytes:
    """PNG/JPEG bytes of an RGB (H, W, 3) or single-channel image."""
    data = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, buffer = cv2.imencode(suffix, data)
    assert ok
    return buffer.tobytes()


def write_ros(
    path: Path,
    n: int = 4,
    color_encoding: str = "rgb8",
    depth_encoding: str = "16UC1",
    camera_info: bool = True,
    depth_offset: int = 0,
    **kwargs: Any,
) -> tuple[Path, np.ndarray, np.ndarray]:
    """A ROS 2 recording of raw colour + depth (+ CameraInfo); returns (path, colours RGB, depth mm)."""
    rgb, mm = colors(n), depths_mm(n)
    with bag(path, **kwargs) as out:
        for k in range(n):
            ns = stamp(k)
            if camera_info:
                out.ros("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(ns), ns)
            out.ros("/camera/color/image_raw", "sensor_msgs/msg/Image", raw_color(ns, color_encoding, rgb[k]), ns)
            d_ns = stamp(k, depth_offset)
            out.ros("/camera/depth/image_raw", "sensor_msgs/msg/Image", raw_depth(d_ns, depth_encoding, mm[k]), d_ns)
    return path, rgb, mm


def raw_color(ns: int, encoding: str, rgb: np.ndarray) -> Any:
    alpha = np.full(rgb.shape[:2] + (1,), 255, np.uint8)
    pixels = {
        "rgb8": rgb,
        "bgr8": rgb[..., ::-1],
        "rgba8": np.concatenate([rgb, alpha], -1),
        "bgra8": np.concatenate([rgb[..., ::-1], alpha], -1),
        "mono8": rgb[..., 0],
    }.get(encoding, rgb)
    return ros_image(ns, encoding, np.ascontiguousarray(pixels))


def raw_depth(ns: int, encoding: str, mm: np.ndarray) -> Any:
    if encoding == "32FC1":
        return ros_image(ns, encoding, mm.astype(np.float32) / 1000)
    return ros_image(ns, encoding, mm)


def expected_color(encoding: str, rgb: np.ndarray) -> np.ndarray:
    return np.repeat(rgb[..., :1], 3, axis=-1) if encoding == "mono8" else rgb


# ------------------------------------------------------------------------------------------- ROS 2 raw


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_ros2_raw_colour_encodings(tmp_path: Path, encoding: str) -> None:
    path, rgb, mm = write_ros(tmp_path / "rec.mcap", color_encoding=encoding)
    seq = open_sequence(path)
    assert seq.format == "mcap" and len(seq) == 4
    for k in range(4):
        color, depth = seq.load(k)
        assert color.dtype == np.uint8 and color.shape == (H, W, 3)
        np.testing.assert_array_equal(color, expected_color(encoding, rgb[k]))
        np.testing.assert_array_equal(depth, mm[k].astype(np.float32) / np.float32(1000))
    assert seq.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, W, H)
    np.testing.assert_array_equal(seq.timestamps, [(T0 + k * DT) / 10**9 for k in range(4)])  # exact division
    assert seq.skipped_messages == 0


def test_ros2_raw_rows_with_padding_and_big_endian_depth(tmp_path: Path) -> None:
    rgb, mm = colors(2), depths_mm(2)
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/cam/info", "sensor_msgs/msg/CameraInfo", ros_camera_info(stamp(0)), stamp(0))
        for k in range(2):
            out.ros(
                "/cam/image", "sensor_msgs/msg/Image", ros_image(stamp(k), "rgb8", rgb[k], step=W * 3 + 4), stamp(k)
            )
            depth = ros_image(stamp(k), "16UC1", mm[k], step=W * 2 + 6, big_endian=True)
            out.ros("/cam/depth", "sensor_msgs/msg/Image", depth, stamp(k))
    seq = open_sequence(tmp_path / "rec.mcap")
    color, depth = seq.load(1)
    np.testing.assert_array_equal(color, rgb[1])
    np.testing.assert_array_equal(depth, mm[1] / np.float32(1000))


def test_ros2_32fc1_depth_nan_and_zero_invalid(tmp_path: Path) -> None:
    mm = depths_mm(1)
    metres = mm[0].astype(np.float32) / 1000
    metres[1, 1], metres[2, 2], metres[3, 3] = np.nan, -1.0, np.inf
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/c/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(T0), T0)
        out.ros("/c/image", "sensor_msgs/msg/Image", ros_image(T0, "rgb8", colors(1)[0]), T0)
        out.ros("/d/image", "sensor_msgs/msg/Image", ros_image(T0, "32FC1", metres), T0)
    _, depth = open_sequence(tmp_path / "rec.mcap").load(0)
    assert depth.dtype == np.float32
    assert depth[1, 1] == 0 and depth[2, 2] == 0 and depth[3, 3] == 0 and depth[0, 0] == 0
    keep = np.isfinite(metres) & (metres > 0)
    np.testing.assert_array_equal(depth[keep], metres[keep])


def test_depth_scale_option_applies_to_16_bit_depth(tmp_path: Path) -> None:
    path, _, mm = write_ros(tmp_path / "rec.mcap", n=1)
    _, depth = open_sequence(path, depth_scale=5000).load(0)
    np.testing.assert_allclose(depth, mm[0] / 5000, rtol=1e-6)


# ------------------------------------------------------------------------------------ ROS 2 compressed


def compressed_depth(mm: np.ndarray, fmt: str = "16UC1; compressedDepth png") -> bytes:
    """compressed_depth_image_transport's payload: 12-byte config header, then a 16-bit PNG."""
    return struct.pack("<iff", 0, 0.0, 0.0) + encode(".png", mm)


@pytest.mark.parametrize("codec", ["jpeg", "png"])
def test_ros2_compressed_colour_and_compressed_depth(tmp_path: Path, codec: str) -> None:
    rgb, mm = smooth_colors(3), depths_mm(3)
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/cam/color/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(T0), T0)
        for k in range(3):
            ns = stamp(k)
            image = ros_compressed(ns, f"rgb8; {codec} compressed bgr8", encode(f".{codec[:3]}", rgb[k]))
            out.ros("/cam/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage", image, ns)
            depth = ros_compressed(ns, "16UC1; compressedDepth png", compressed_depth(mm[k]))
            out.ros("/cam/depth/image_raw/compressedDepth", "sensor_msgs/msg/CompressedImage", depth, ns)
    seq = open_sequence(tmp_path / "rec.mcap")
    assert len(seq) == 3
    color, depth = seq.load(2)
    if codec == "png":
        np.testing.assert_array_equal(color, rgb[2])
    else:
        assert np.abs(color.astype(int) - rgb[2]).mean() < 3
    np.testing.assert_array_equal(depth, mm[2] / np.float32(1000))


def test_ros2_compressed_depth_32fc1_inverse_quantised(tmp_path: Path) -> None:
    mm = depths_mm(1)[0]
    metres = mm.astype(np.float64) / 1000
    quant_a, quant_b = 100.0 * 10.5, -100.0  # the transport's depth_quantization 100, depth_max 10
    inverse = np.where(metres > 0, quant_a / np.where(metres > 0, metres, 1) + quant_b, 0)
    payload = struct.pack("<iff", 0, quant_a, quant_b) + encode(".png", np.round(inverse).astype(np.uint16))
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/c/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(T0), T0)
        out.ros("/c/image", "sensor_msgs/msg/Image", ros_image(T0, "rgb8", colors(1)[0]), T0)
        depth = ros_compressed(T0, "32FC1; compressedDepth png", payload)
        out.ros("/d/image/compressedDepth", "sensor_msgs/msg/CompressedImage", depth, T0)
    _, depth = open_sequence(tmp_path / "rec.mcap").load(0)
    assert (depth[mm == 0] == 0).all()
    np.testing.assert_allclose(depth[mm > 0], metres[mm > 0], rtol=0.01)


def test_ros2_camera_info_distortion(tmp_path: Path) -> None:
    D = (0.1, -0.2, 0.001, 0.002, 0.05)
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/c/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(T0, D), T0)
        out.ros("/c/image", "sensor_msgs/msg/Image", ros_image(T0, "rgb8", colors(1)[0]), T0)
        out.ros("/d/image", "sensor_msgs/msg/Image", ros_image(T0, "16UC1", depths_mm(1)[0]), T0)
    intrinsics = open_sequence(tmp_path / "rec.mcap").intrinsics
    assert intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, W, H, D)


def test_ros2_tf_chain_gives_interpolated_ground_truth(tmp_path: Path) -> None:
    """world -> base (moving, /tf, samples between the frames) -> camera (static, /tf_static)."""
    n = 5
    rng = np.random.default_rng(3)
    T_base_cam = make_pose(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    base = [make_pose(so3_exp(np.array([0.0, 0.0, 0.1 * k])), np.array([0.05 * k, 0.0, 0.0])) for k in range(2 * n)]
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/tf_static", "tf2_msgs/msg/TFMessage", ros_tf(T0, "base", "camera", T_base_cam), T0)
        out.ros("/c/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(T0), T0)
        for j in range(2 * n):  # at the frame stamps and half-way between them
            ns = T0 + j * DT // 2
            out.ros("/tf", "tf2_msgs/msg/TFMessage", ros_tf(ns, "world", "base", base[j]), ns)
        for k in range(n):
            out.ros("/c/image", "sensor_msgs/msg/Image", ros_image(stamp(k), "rgb8", colors(1)[0]), stamp(k))
            out.ros("/d/image", "sensor_msgs/msg/Image", ros_image(stamp(k), "16UC1", depths_mm(1)[0]), stamp(k))
    seq = open_sequence(tmp_path / "rec.mcap", pose_frame="camera", world_frame="world")
    assert seq.has_ground_truth and len(seq.ground_truth) == n
    for k in range(n):
        np.testing.assert_allclose(seq.gt_pose(k), base[2 * k] @ T_base_cam, atol=1e-6)
    assert open_sequence(tmp_path / "rec.mcap").ground_truth is None  # no pose_frame, no ground truth
    root = open_sequence(tmp_path / "rec.mcap", pose_frame="camera")  # world_frame defaults to the root
    np.testing.assert_allclose(root.ground_truth.poses, seq.ground_truth.poses)
    with pytest.raises(InputError, match="pose_frame 'nope'"):
        open_sequence(tmp_path / "rec.mcap", pose_frame="nope")
    with pytest.raises(InputError, match="no chain of transforms"):
        open_sequence(tmp_path / "rec.mcap", pose_frame="base", world_frame="camera")


# --------------------------------------------------------------------------------------------- Foxglove


def foxglove_json_frames(out: Bag, rgb: np.ndarray, mm: np.ndarray, poses: np.ndarray) -> None:
    for k in range(len(rgb)):
        ns = stamp(k)
        time = {"sec": ns // 10**9, "nsec": ns % 10**9}
        out.json(
            "/calibration",
            "foxglove.CameraCalibration",
            {
                "timestamp": time,
                "frame_id": "cam",
                "width": W,
                "height": H,
                "distortion_model": "plumb_bob",
                "D": [],
                "K": list(K),
                "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
                "P": [0] * 12,
            },
            ns,
        )
        data = base64.b64encode(rgb[k].tobytes()).decode()
        out.json(
            "/color",
            "foxglove.RawImage",
            {
                "timestamp": time,
                "frame_id": "cam",
                "width": W,
                "height": H,
                "encoding": "rgb8",
                "step": 3 * W,
                "data": data,
            },
            ns,
        )
        png = base64.b64encode(encode(".png", mm[k])).decode()
        out.json(
            "/depth",
            "foxglove.CompressedImage",
            {"timestamp": time, "frame_id": "cam", "format": "png", "data": png},
            ns,
        )
        t, q = poses[k][:3, 3], _quaternion(poses[k])
        out.json(
            "/transforms",
            "foxglove.FrameTransform",
            {
                "timestamp": time,
                "parent_frame_id": "world",
                "child_frame_id": "cam",
                "translation": dict(zip("xyz", t.tolist(), strict=True)),
                "rotation": dict(zip("xyzw", q.tolist(), strict=True)),
            },
            ns,
        )


def _quaternion(pose: np.ndarray) -> np.ndarray:
    from recon.geometry import matrix_to_quaternion

    return matrix_to_quaternion(pose[:3, :3])


def random_poses(n: int, seed: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([make_pose(so3_exp(0.3 * rng.normal(size=3)), rng.normal(size=3)) for _ in range(n)])


def check_foxglove(path: Path, rgb: np.ndarray, mm: np.ndarray, poses: np.ndarray, color_jpeg: bool = False) -> None:
    seq = open_sequence(path, pose_frame="cam")
    assert len(seq) == len(rgb)
    assert seq.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, W, H)
    for k in range(len(rgb)):
        color, depth = seq.load(k)
        if color_jpeg:
            assert np.abs(color.astype(int) - rgb[k]).mean() < 3
        else:
            np.testing.assert_array_equal(color, rgb[k])
        np.testing.assert_array_equal(depth, mm[k] / np.float32(1000))
        np.testing.assert_allclose(seq.gt_pose(k), poses[k], atol=1e-9)


def test_foxglove_json(tmp_path: Path) -> None:
    rgb, mm, poses = colors(3), depths_mm(3), random_poses(3)
    with bag(tmp_path / "fox.mcap") as out:
        foxglove_json_frames(out, rgb, mm, poses)
    check_foxglove(tmp_path / "fox.mcap", rgb, mm, poses)


def test_foxglove_protobuf(tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.timestamp_pb2 import Timestamp

    rgb, mm, poses = smooth_colors(3), depths_mm(3), random_poses(3)
    with bag(tmp_path / "fox.mcap", compression=CompressionType.NONE) as out:
        for k in range(3):
            ns = stamp(k)
            time = Timestamp(seconds=ns // 10**9, nanos=ns % 10**9)
            out.proto(
                "/cam/calibration",
                CameraCalibration(
                    timestamp=time, frame_id="cam", width=W, height=H, distortion_model="plumb_bob", K=list(K)
                ),
                ns,
            )
            out.proto(
                "/cam/color",
                CompressedImage(timestamp=time, frame_id="cam", format="jpeg", data=encode(".jpg", rgb[k])),
                ns,
            )
            depth = RawImage(
                timestamp=time,
                frame_id="cam",
                width=W,
                height=H,
                encoding="16UC1",
                step=2 * W,
                data=mm[k].astype("<u2").tobytes(),
            )
            out.proto("/cam/depth", depth, ns)
            transform = FrameTransform(timestamp=time, parent_frame_id="world", child_frame_id="cam")
            transform.translation.x, transform.translation.y, transform.translation.z = poses[k][:3, 3]
            q = _quaternion(poses[k])
            transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w = q
            out.proto("/tf", transform, ns)
    check_foxglove(tmp_path / "fox.mcap", rgb, mm, poses, color_jpeg=True)


# ----------------------------------------------------------------------------------- layouts and chunks


def test_unchunked_and_zstd_recordings(tmp_path: Path) -> None:
    path, rgb, mm = write_ros(tmp_path / "flat.mcap", chunked=False)
    np.testing.assert_array_equal(open_sequence(path).load(3)[0], rgb[3])
    path, rgb, mm = write_ros(tmp_path / "zstd.mcap", compression=CompressionType.ZSTD)
    color, depth = open_sequence(path).load(2)
    np.testing.assert_array_equal(color, rgb[2])
    np.testing.assert_array_equal(depth, mm[2] / np.float32(1000))


def test_rosbag2_folder_of_split_files(tmp_path: Path) -> None:
    folder = tmp_path / "bag"
    folder.mkdir()
    rgb, mm = colors(4), depths_mm(4)
    for part, ks in enumerate([(0, 1), (2, 3)]):
        with bag(folder / f"bag_{part}.mcap") as out:
            for k in ks:
                out.ros("/c/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(stamp(k)), stamp(k))
                out.ros("/c/image", "sensor_msgs/msg/Image", ros_image(stamp(k), "rgb8", rgb[k]), stamp(k))
                out.ros("/d/image", "sensor_msgs/msg/Image", ros_image(stamp(k), "16UC1", mm[k]), stamp(k))
    (folder / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  storage_identifier: mcap\n"
        "  relative_file_paths:\n  - bag_0.mcap\n  - bag_1.mcap\n"
    )
    assert detect_format(folder).name == "mcap"
    seq = open_sequence(folder)
    assert seq.name == "bag" and len(seq) == 4
    for k in range(4):
        np.testing.assert_array_equal(seq.load(k)[0], rgb[k])


def test_can_read_checks_content_and_imports_nothing(tmp_path: Path) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap", n=1)
    renamed = tmp_path / "recording.bin"
    path.rename(renamed)
    assert FORMATS["mcap"].can_read(renamed)
    (tmp_path / "other.bin").write_bytes(b"not an mcap file")
    assert not FORMATS["mcap"].can_read(tmp_path / "other.bin")
    assert len(open_sequence(renamed)) == 1
    code = (
        "import sys; from pathlib import Path; import recon.io as io; "
        f"assert io.FORMATS['mcap'].can_read(Path({str(renamed)!r})); "
        "assert io.detect_format(Path(sys.argv[1])).name == 'mcap'; "
        "assert 'mcap' not in sys.modules and 'mcap_ros2' not in sys.modules, 'mcap imported'"
    )
    subprocess.run([sys.executable, "-c", code, str(renamed)], check=True, timeout=60)


def test_loader_pickles(tmp_path: Path) -> None:
    path, rgb, _ = write_ros(tmp_path / "rec.mcap", n=2)
    seq = open_sequence(path)
    seq.load(0)
    loader = pickle.loads(pickle.dumps(seq.load))
    np.testing.assert_array_equal(loader(1)[0], rgb[1])


# ------------------------------------------------------------------------------------------- selection


def test_ambiguous_topics_are_listed_and_chosen_by_option(tmp_path: Path) -> None:
    rgb = colors(2)
    with bag(tmp_path / "rec.mcap") as out:
        for k in range(2):
            ns = stamp(k)
            out.ros("/left/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(ns), ns)
            out.ros(
                "/right/camera_info",
                "sensor_msgs/msg/CameraInfo",
                ros_camera_info(ns, k=(40, 0, 16, 0, 40, 12, 0, 0, 1)),
                ns,
            )
            out.ros("/left/image_raw", "sensor_msgs/msg/Image", ros_image(ns, "rgb8", rgb[k]), ns)
            out.ros("/right/image_raw", "sensor_msgs/msg/Image", raw_color(ns, "bgr8", rgb[k]), ns)
            out.ros("/left/ir", "sensor_msgs/msg/Image", ros_image(ns, "mono8", rgb[k, ..., 0]), ns)
            out.ros("/solo/image_raw", "sensor_msgs/msg/Image", ros_image(ns, "rgb8", rgb[k]), ns)
            out.ros("/depth/image_raw", "sensor_msgs/msg/Image", ros_image(ns, "16UC1", depths_mm(1)[0]), ns)
    with pytest.raises(InputError, match="several colour image topics") as error:
        open_sequence(tmp_path / "rec.mcap")
    message = str(error.value)
    assert "/left/image_raw" in message and "/right/image_raw" in message and "/left/ir" not in message
    assert "\n" not in message and "input.color_topic" in message
    right = open_sequence(tmp_path / "rec.mcap", color_topic="/right/image_raw")
    assert right.intrinsics.fx == 40  # the camera info beside the colour topic
    np.testing.assert_array_equal(right.load(1)[0], rgb[1])
    assert open_sequence(tmp_path / "rec.mcap", color_topic="/left/ir").intrinsics.fx == 30
    with pytest.raises(InputError, match="several camera info topics"):
        open_sequence(tmp_path / "rec.mcap", color_topic="/solo/image_raw", camera_info_topic="", depth_topic="")
    solo = open_sequence(tmp_path / "rec.mcap", color_topic="/solo/image_raw", camera_info_topic="/right/camera_info")
    assert solo.intrinsics.fx == 40
    with pytest.raises(InputError, match="holds depth images"):
        open_sequence(tmp_path / "rec.mcap", color_topic="/depth/image_raw")
    with pytest.raises(InputError, match="no topic '/nope'"):
        open_sequence(tmp_path / "rec.mcap", color_topic="/nope")
    with pytest.raises(ConfigError, match="no option"):
        open_sequence(tmp_path / "rec.mcap", colour_topic="/left/image_raw")


# ------------------------------------------------------------------------------------------- bad input


def test_truncated_recording(tmp_path: Path) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap")
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 3, 100):
        path.write_bytes(data[:cut])
        with pytest.raises(InputError, match="truncated") as error:
            open_sequence(path, index_dir=tmp_path / f"index-{cut}")
        assert str(path) in str(error.value) and "byte 8 " not in str(error.value)


def test_corrupt_chunk_and_bad_magic(tmp_path: Path) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap", compression=CompressionType.NONE)
    data = bytearray(path.read_bytes())
    middle = len(data) // 3
    data[middle : middle + 64] = bytes(64)  # zero out part of a chunk: its CRC no longer matches
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match="corrupt|truncated"):
        open_sequence(path)
    (tmp_path / "fake.mcap").write_bytes(b"definitely not mcap data")
    with pytest.raises(InputError, match="not an MCAP file"):
        open_sequence(tmp_path / "fake.mcap")


def test_no_image_topics(tmp_path: Path) -> None:
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/c/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(T0), T0)
        out.ros("/tf", "tf2_msgs/msg/TFMessage", ros_tf(T0, "world", "cam", np.eye(4)), T0)
    with pytest.raises(InputError, match="no image topics") as error:
        open_sequence(tmp_path / "rec.mcap")
    assert "/c/camera_info" in str(error.value)


def test_colour_and_depth_that_never_pair(tmp_path: Path) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap", depth_offset=DT // 2)  # 16.7 ms apart
    with pytest.raises(InputError, match="never pair within max_dt=0.01") as error:
        open_sequence(path, max_dt=0.01)
    assert "/camera/color/image_raw" in str(error.value) and "/camera/depth/image_raw" in str(error.value)
    assert len(open_sequence(path)) == 4  # the default 0.02 s pairs them


def test_unknown_encoding(tmp_path: Path) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap", color_encoding="yuv422")
    with pytest.raises(InputError, match="unsupported image encoding 'yuv422'") as error:
        open_sequence(path)
    assert "/camera/color/image_raw" in str(error.value)
    with pytest.raises(InputError, match="yuv422"):
        open_sequence(path, color_topic="/camera/color/image_raw")


def test_camera_info_missing_unless_intrinsics_passed(tmp_path: Path) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap", camera_info=False)
    with pytest.raises(InputError, match="no intrinsics: no camera info topic"):
        open_sequence(path)
    seq = open_sequence(path, intrinsics="30,31,15.5,11.5")
    assert (seq.intrinsics.fx, seq.intrinsics.width) == (30.0, W)


def test_a_few_corrupt_messages_are_skipped_with_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    rgb, mm = colors(6), depths_mm(6)
    with bag(tmp_path / "rec.mcap") as out:
        out.ros("/c/camera_info", "sensor_msgs/msg/CameraInfo", ros_camera_info(T0), T0)
        for k in range(6):
            ns = stamp(k)
            if k in (1, 4):
                out.raw("/c/image", "sensor_msgs/msg/Image", b"\x00\x01\x00\x00garbage", ns)
            else:
                out.ros("/c/image", "sensor_msgs/msg/Image", ros_image(ns, "rgb8", rgb[k]), ns)
            out.ros("/d/image", "sensor_msgs/msg/Image", ros_image(ns, "16UC1", mm[k]), ns)
        bad = ros_compressed(stamp(6), "jpeg", encode(".jpg", rgb[0])[:-40])  # a cut-off JPEG
        out.ros("/c/image/compressed", "sensor_msgs/msg/CompressedImage", bad, stamp(6))
    with caplog.at_level(logging.WARNING, logger="recon.io.mcap.reader"):
        seq = open_sequence(tmp_path / "rec.mcap", color_topic="/c/image")
    assert len(seq) == 4 and seq.skipped_messages == 2
    assert list(seq.frame_ids) == [0, 1, 2, 3]
    assert "skipped 2 undecodable messages" in caplog.text and "/c/image: 2 of 6" in caplog.text
    for i, k in enumerate((0, 2, 3, 5)):
        np.testing.assert_array_equal(seq.load(i)[0], rgb[k])
    with pytest.raises(InputError, match="truncated JPEG"):
        open_sequence(tmp_path / "rec.mcap", color_topic="/c/image/compressed")


# ------------------------------------------------------------------------------------------------ index


def test_index_is_cached_reused_and_invalidated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap", n=3)
    assert len(open_sequence(path)) == 3
    index_file = tmp_path / ".recon-index" / "rec.mcap.index.npz"
    assert index_file.is_file()
    before = index_file.stat().st_mtime_ns

    def no_rescan(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("the recording was scanned again")

    with monkeypatch.context() as patch:
        patch.setattr(mcap_cache, "build_index", no_rescan)
        assert len(open_sequence(path)) == 3
    assert index_file.stat().st_mtime_ns == before

    write_ros(path, n=5)  # the recording changes: size and mtime differ
    assert len(open_sequence(path)) == 5
    assert index_file.stat().st_mtime_ns != before


def test_index_dir_option_and_fallback_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "data").mkdir()
    path, _, _ = write_ros(tmp_path / "data" / "rec.mcap", n=2)
    open_sequence(path, index_dir=tmp_path / "indexes")
    assert len(list((tmp_path / "indexes").glob("rec.mcap-*.index.npz"))) == 1
    assert not (tmp_path / "data" / ".recon-index").exists()

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    real_save = mcap_cache.save_index

    def save(index: Any, location: Path) -> None:
        if ".recon-index" in str(location):
            raise PermissionError(13, "read-only folder")
        real_save(index, location)

    monkeypatch.setattr(mcap_cache, "save_index", save)
    assert len(open_sequence(path)) == 2
    assert len(list((tmp_path / "cache" / "recon").glob("rec.mcap-*.index.npz"))) == 1


# ----------------------------------------------------------------------------------------- conversion


@pytest.mark.parametrize(
    ("folder", "frames", "exact_depth"),
    [("tum-fr1-desk-9", None, False), ("sun3d-studyroom/fragment-2-rgbd-frames", 10, True)],
)
def test_shared_sequence_to_mcap_and_back(
    shared_data: Path, tmp_path: Path, folder: str, frames: int | None, exact_depth: bool
) -> None:
    source = open_sequence(shared_data / folder)
    if frames:
        source = source.select(range(frames))
    out = convert_sequence(source, tmp_path / "out.mcap", "mcap")
    assert out == tmp_path / "out.mcap" and output_format(out) == "mcap"
    seq = open_sequence(out)
    assert seq.format == "mcap" and len(seq) == len(source)
    assert seq.intrinsics == source.intrinsics
    # MCAP stamps are integer nanoseconds: Unix times (TUM) come back as the same float, small ones to 1 ns
    np.testing.assert_allclose(seq.timestamps, source.timestamps, rtol=0, atol=0.5e-9)
    if source.timestamps[0] > 1e9:
        np.testing.assert_array_equal(seq.timestamps, source.timestamps)
    for k in range(len(seq)):
        (c0, d0), (c1, d1) = source.load(k), seq.load(k)
        np.testing.assert_array_equal(c1, c0)
        if exact_depth:  # depth on a millimetre grid survives 16UC1 exactly
            np.testing.assert_array_equal(d1, d0)
        else:  # TUM's 0.2 mm steps round to the millimetre
            assert np.abs(d1 - d0).max() <= 0.0005 + 1e-6
    assert seq.has_ground_truth and len(seq.ground_truth) == len(source.ground_truth)
    np.testing.assert_array_equal(seq.ground_truth_index, source.ground_truth_index)
    np.testing.assert_allclose(seq.ground_truth.poses[:, :3, 3], source.ground_truth.poses[:, :3, 3], atol=1e-9)
    # TF carries rotations as quaternions: SUN3D's rotation matrices are orthonormal only to ~7e-6
    np.testing.assert_allclose(seq.ground_truth.poses[:, :3, :3], source.ground_truth.poses[:, :3, :3], atol=1e-5)
    if folder.startswith("tum"):
        np.testing.assert_allclose(seq.ground_truth.poses, source.ground_truth.poses, atol=1e-12)


def test_convert_mcap_to_tum_and_guard_destinations(tmp_path: Path) -> None:
    path, rgb, mm = write_ros(tmp_path / "rec.mcap", n=3)
    seq = open_sequence(path)
    folder = convert_sequence(seq, tmp_path / "tum", output_format(tmp_path / "tum"))
    tum = open_sequence(folder)
    assert tum.format == "tum" and len(tum) == 3 and tum.intrinsics == seq.intrinsics
    np.testing.assert_allclose(tum.timestamps, seq.timestamps, atol=1e-6)
    color, depth = tum.load(2)
    np.testing.assert_array_equal(color, rgb[2])
    np.testing.assert_allclose(depth, mm[2] / 1000, atol=1e-4)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tum")]  # no temporary folder left
    with pytest.raises(InputError, match="already exists"):
        convert_sequence(seq, folder, "tum")
    with pytest.raises(InputError, match="own source"):
        convert_sequence(seq, path, "mcap", overwrite=True)
    with pytest.raises(ConfigError, match="unknown output format"):
        convert_sequence(seq, tmp_path / "x", "ply")  # type: ignore[arg-type]
    convert_sequence(seq, folder, "tum", overwrite=True)
    assert len(open_sequence(folder)) == 3


def test_interrupted_mcap_conversion_leaves_nothing(tmp_path: Path) -> None:
    path, _, _ = write_ros(tmp_path / "rec.mcap", n=3)
    seq = open_sequence(path)
    real = seq.load

    def failing(i: int) -> tuple[np.ndarray, np.ndarray]:
        if i == 2:
            raise KeyboardInterrupt
        return real(i)

    seq.load = failing
    with pytest.raises(KeyboardInterrupt):
        convert_sequence(seq, tmp_path / "out.mcap", "mcap")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".recon-index", "rec.mcap"]


def test_depth_to_millimetres() -> None:
    depth = np.array([[0.0, 1.2344, np.nan], [70.0, -1.0, 0.0016]], dtype=np.float32)
    mm, bad = depth_to_millimetres(depth)
    assert mm.dtype == np.uint16 and bad == 3
    np.testing.assert_array_equal(mm, [[0, 1234, 0], [0, 0, 2]])
