"""The MCAP messages recon reads, decoded with the schema stored in the recording and normalised.

Schemas understood (``SCHEMA_KINDS``): ROS 2 (CDR) ``sensor_msgs/msg/Image``, ``CompressedImage``,
``CameraInfo``, ``tf2_msgs/msg/TFMessage``, ``geometry_msgs/msg/TransformStamped``; Foxglove (protobuf or
JSON) ``foxglove.RawImage``, ``CompressedImage``, ``CameraCalibration``, ``FrameTransform(s)``.

Every decoded message becomes one of the small dataclasses below, so the reader never sees which of the
three encodings a recording used. Pixel decoding (``color_pixels`` / ``depth_metres``) follows recon's
conventions: colour (H, W, 3) uint8 RGB, depth (H, W) float32 metres with 0 for invalid.

Imported only when an MCAP is opened (it imports ``mcap``, ``mcap_ros2`` and ``mcap_protobuf`` lazily).
"""

from __future__ import annotations

import base64
import json
import logging
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

logger = logging.getLogger(__name__)

RAW, COMPRESSED, CALIBRATION, TRANSFORM = "raw", "compressed", "calibration", "transform"
"""Message kinds: raw image, compressed image, camera calibration, transforms."""

SCHEMA_KINDS: dict[str, str] = {
    "sensor_msgs/msg/Image": RAW,
    "sensor_msgs/msg/CompressedImage": COMPRESSED,
    "sensor_msgs/msg/CameraInfo": CALIBRATION,
    "tf2_msgs/msg/TFMessage": TRANSFORM,
    "geometry_msgs/msg/TransformStamped": TRANSFORM,
    "foxglove.RawImage": RAW,
    "foxglove.CompressedImage": COMPRESSED,
    "foxglove.CameraCalibration": CALIBRATION,
    "foxglove.FrameTransform": TRANSFORM,
    "foxglove.FrameTransforms": TRANSFORM,
}

COLOR_ENCODINGS: dict[str, int] = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
"""Raw colour encodings and their bytes per pixel."""
DEPTH_ENCODINGS: dict[str, int] = {"16uc1": 2, "mono16": 2, "32fc1": 4}
"""Raw depth encodings (16UC1 / mono16: integer units, millimetres by default; 32FC1: metres)."""
COMPRESSED_FORMATS = ("jpeg", "png", "compressedDepth png")

_PNG = b"\x89PNG\r\n\x1a\n"
_JPEG = b"\xff\xd8"
_DEPTH_HEADER = 12
"""compressed_depth_image_transport's ConfigHeader: int32 format + float32 depthQuantA, depthQuantB."""


@dataclass(frozen=True)
class RawImage:
    """An uncompressed image: ``height`` rows of ``step`` bytes in ``data``."""

    stamp_ns: int
    width: int
    height: int
    encoding: str
    step: int
    big_endian: bool
    data: bytes


@dataclass(frozen=True)
class CompressedImage:
    """A JPEG / PNG image (``format`` as recorded, e.g. ``jpeg`` or ``16UC1; compressedDepth png``)."""

    stamp_ns: int
    format: str
    data: bytes


@dataclass(frozen=True)
class Calibration:
    """Camera calibration: K (9, row-major, pixels), distortion D and its model, image size."""

    stamp_ns: int
    width: int
    height: int
    K: tuple[float, ...]
    D: tuple[float, ...]
    model: str


@dataclass(frozen=True)
class Transform:
    """Pose of frame ``child`` in frame ``parent`` (T_parent_child): translation (m), quaternion (x, y, z, w)."""

    stamp_ns: int
    parent: str
    child: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]


Decoded = RawImage | CompressedImage | Calibration | list[Transform]


# ------------------------------------------------------------------------------------------------ schemas


def schema_kind(schema_name: str, schema_encoding: str, message_encoding: str) -> str | None:
    """The kind of message a channel carries (``RAW`` ...), or None when recon does not read it."""
    name = canonical_schema_name(schema_name, schema_encoding)
    kind = SCHEMA_KINDS.get(name)
    if kind is None:
        return None
    if name.startswith("foxglove.") and message_encoding not in ("protobuf", "json"):
        return None
    if not name.startswith("foxglove.") and (message_encoding != "cdr" or schema_encoding != "ros2msg"):
        return None
    return kind


def canonical_schema_name(schema_name: str, schema_encoding: str) -> str:
    """ROS 2 names with the ``/msg/`` part (``sensor_msgs/Image`` -> ``sensor_msgs/msg/Image``)."""
    parts = schema_name.split("/")
    if schema_encoding.startswith("ros2") and len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return schema_name


def make_decoder(
    schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str
) -> Callable[[bytes], Any]:
    """A function decoding one message payload with the recording's own schema.

    ROS 2 messages decode to attribute objects (mcap_ros2), protobuf to messages (mcap_protobuf), JSON
    to dicts. Raises ValueError when the schema cannot be used.
    """
    if message_encoding == "json":
        return json.loads
    from mcap.records import Schema

    schema = Schema(id=1, name=schema_name, encoding=schema_encoding, data=schema_data)
    if message_encoding == "cdr":
        from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

        decoder = Ros2DecoderFactory().decoder_for("cdr", schema)
    elif message_encoding == "protobuf":
        from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

        decoder = ProtobufDecoderFactory().decoder_for("protobuf", schema)
    else:
        decoder = None
    if decoder is None:
        raise ValueError(f"no decoder for {message_encoding} messages with a {schema_encoding} schema")
    return decoder


# -------------------------------------------------------------------------------------------- normalising


def normalise(kind: str, message: Any) -> Decoded:
    """The dataclass for a decoded message of ``kind``; ValueError/TypeError/KeyError when fields are missing."""
    if kind == RAW:
        return _raw_image(message)
    if kind == COMPRESSED:
        return CompressedImage(_stamp(message), str(_field(message, "format")), _bytes(_field(message, "data")))
    if kind == CALIBRATION:
        return _calibration(message)
    return _transforms(message)


def _field(message: Any, *names: str, default: Any = None) -> Any:
    """The first of ``names`` present on ``message`` (an attribute object or a JSON dict)."""
    for name in names:
        if isinstance(message, Mapping):
            if name in message:
                return message[name]
        elif hasattr(message, name):
            return getattr(message, name)
    if default is not None:
        return default
    raise KeyError(f"message has no field {names[0]!r}")


def _time_ns(value: Any) -> int:
    """Nanoseconds of a ROS ``Time`` (sec, nanosec), protobuf ``Timestamp`` (seconds, nanos) or JSON time."""
    seconds = _field(value, "sec", "seconds", default=0)
    nanos = _field(value, "nanosec", "nanos", "nsec", default=0)
    return int(seconds) * 1_000_000_000 + int(nanos)


def _stamp(message: Any) -> int:
    """Header stamp (ROS 2) or ``timestamp`` (Foxglove) in nanoseconds."""
    header = _field(message, "header", default=False)
    if header is not False:
        return _time_ns(_field(header, "stamp"))
    return _time_ns(_field(message, "timestamp", default={}))


def _bytes(value: Any) -> bytes:
    """Image bytes: ``bytes`` as decoded, or base64 text (Foxglove JSON)."""
    if isinstance(value, str):
        return base64.b64decode(value)
    if isinstance(value, (list, tuple)):
        return bytes(value)
    return bytes(value)


def _raw_image(message: Any) -> RawImage:
    width, height = int(_field(message, "width")), int(_field(message, "height"))
    step = int(_field(message, "step", default=0))
    return RawImage(
        stamp_ns=_stamp(message),
        width=width,
        height=height,
        encoding=str(_field(message, "encoding")),
        step=step,
        big_endian=bool(_field(message, "is_bigendian", default=0)),
        data=_bytes(_field(message, "data")),
    )


def _calibration(message: Any) -> Calibration:
    K = tuple(float(v) for v in _field(message, "k", "K"))
    D = tuple(float(v) for v in _field(message, "d", "D", default=()))
    model = str(_field(message, "distortion_model", default=""))
    width, height = int(_field(message, "width", default=0)), int(_field(message, "height", default=0))
    if len(K) != 9:
        raise ValueError(f"camera matrix K has {len(K)} values, expected 9")
    return Calibration(_stamp(message), width, height, K, D, model)


def _transforms(message: Any) -> list[Transform]:
    """TFMessage / FrameTransforms -> every transform; TransformStamped / FrameTransform -> one."""
    items = _field(message, "transforms", default=False)
    if items is False:
        items = [message]
    return [_transform(item) for item in items]


def _transform(item: Any) -> Transform:
    if _field(item, "transform", default=False) is not False:  # geometry_msgs/TransformStamped
        header = _field(item, "header")
        parent, stamp = str(_field(header, "frame_id")), _time_ns(_field(header, "stamp"))
        child = str(_field(item, "child_frame_id"))
        body = _field(item, "transform")
        t, q = _field(body, "translation"), _field(body, "rotation")
    else:  # foxglove.FrameTransform
        parent, child = str(_field(item, "parent_frame_id")), str(_field(item, "child_frame_id"))
        stamp = _time_ns(_field(item, "timestamp", default={}))
        t, q = _field(item, "translation", default={}), _field(item, "rotation", default={})
    translation = tuple(float(_field(t, axis, default=0.0)) for axis in "xyz")
    rotation = tuple(float(_field(q, axis, default=0.0)) for axis in "xyzw")
    return Transform(stamp, parent, child, translation, rotation)  # type: ignore[arg-type]


# -------------------------------------------------------------------------------------------- validation


def raw_problem(image: RawImage) -> str:
    """Why ``image`` cannot be decoded ("" when it can): unknown encoding, sizes that do not add up."""
    encoding = image.encoding.lower()
    bpp = COLOR_ENCODINGS.get(encoding) or DEPTH_ENCODINGS.get(encoding)
    if bpp is None:
        known = ", ".join([*COLOR_ENCODINGS, "16UC1", "mono16", "32FC1"])
        return f"unsupported image encoding {image.encoding!r} (supported: {known})"
    if image.width <= 0 or image.height <= 0:
        return f"image of {image.width}x{image.height} pixels"
    step = image.step or image.width * bpp
    if step < image.width * bpp or len(image.data) < step * image.height:
        return (
            f"{image.encoding} image of {image.width}x{image.height} with step {image.step} needs "
            f"{step * image.height} bytes, has {len(image.data)}"
        )
    return ""


def raw_role(image: RawImage) -> str:
    """``color`` or ``depth`` by encoding (call after ``raw_problem`` returned "")."""
    return "depth" if image.encoding.lower() in DEPTH_ENCODINGS else "color"


def compressed_problem(image: CompressedImage) -> str:
    """Why ``image`` cannot be decoded ("" when it looks like a complete JPEG or PNG)."""
    fmt = image.format.lower()
    if "compresseddepth" in fmt and "rvl" in fmt:
        return f"unsupported compressedDepth codec in format {image.format!r} (supported: png)"
    payload = _payload(image)
    if payload.startswith(_PNG):
        return "" if payload[-8:-4] == b"IEND" else "truncated PNG"
    if payload.startswith(_JPEG):
        return "" if payload.rstrip(b"\x00")[-2:] == b"\xff\xd9" else "truncated JPEG"
    if payload[:4] == b"RIFF" and payload[8:12] == b"WEBP":
        return ""
    return f"not a JPEG or PNG image (format {image.format!r}; supported: {', '.join(COMPRESSED_FORMATS)})"


def compressed_role(image: CompressedImage, decoded: np.ndarray) -> str:
    """``depth`` for compressedDepth, 16-bit formats or 16-bit single-channel pixels; else ``color``."""
    fmt = image.format.lower()
    if "compresseddepth" in fmt or any(e in fmt for e in ("16uc1", "mono16", "32fc1")):
        return "depth"
    return "depth" if decoded.ndim == 2 and decoded.dtype == np.uint16 else "color"


def image_problem(image: RawImage | CompressedImage) -> str:
    """``raw_problem`` or ``compressed_problem``."""
    return raw_problem(image) if isinstance(image, RawImage) else compressed_problem(image)


# ---------------------------------------------------------------------------------------------- pixels


def decode_compressed(image: CompressedImage) -> np.ndarray:
    """The pixels as OpenCV decodes them (BGR(A), grey or uint16); ValueError when they do not decode."""
    payload = np.frombuffer(_payload(image), dtype=np.uint8)
    pixels = cv2.imdecode(payload, cv2.IMREAD_UNCHANGED) if payload.size else None
    if pixels is None:
        raise ValueError(f"cannot decode {image.format or 'compressed'} image (corrupt or truncated)")
    return pixels


def color_pixels(image: RawImage | CompressedImage) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a colour image message."""
    if isinstance(image, CompressedImage):
        return _bgr_to_rgb(decode_compressed(image))
    encoding = image.encoding.lower()
    bpp = COLOR_ENCODINGS.get(encoding)
    if bpp is None:
        raise ValueError(f"image encoding {image.encoding!r} is not a colour encoding")
    pixels = _rows(image, bpp, np.dtype(np.uint8)).reshape(image.height, image.width, bpp)
    if encoding == "mono8":
        return np.repeat(pixels, 3, axis=2)
    if encoding == "bgr8":
        return np.ascontiguousarray(pixels[..., ::-1])
    if encoding == "bgra8":
        return np.ascontiguousarray(pixels[..., 2::-1])
    return np.array(pixels[..., :3])  # rgb8 / rgba8; always a writable copy


def depth_metres(image: RawImage | CompressedImage, depth_scale: float) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid, from a depth image message.

    Integer depth (16UC1, mono16, 16-bit PNG, compressedDepth of 16UC1) holds ``depth_scale`` units per
    metre; 32FC1 is metres (NaN, inf and values <= 0 become 0); compressedDepth of 32FC1 is inverse depth
    quantised as compressed_depth_image_transport does (depth = A / (v - B), v = 0 invalid).
    """
    if isinstance(image, CompressedImage):
        return _compressed_depth(image, depth_scale)
    encoding = image.encoding.lower()
    if encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"image encoding {image.encoding!r} is not a depth encoding")
    order = ">" if image.big_endian else "<"
    if encoding == "32fc1":
        depth = _rows(image, 4, np.dtype(f"{order}f4")).astype(np.float32)
        depth[~np.isfinite(depth) | (depth <= 0)] = 0.0
        return depth
    raw = _rows(image, 2, np.dtype(f"{order}u2"))
    return raw.astype(np.float32) / np.float32(depth_scale)


def _compressed_depth(image: CompressedImage, depth_scale: float) -> np.ndarray:
    pixels = decode_compressed(image)
    if pixels.ndim != 2 or pixels.dtype != np.uint16:
        raise ValueError(f"depth image decodes to {pixels.dtype} with shape {pixels.shape}, expected 16-bit grey")
    fmt = image.format.lower()
    if "compresseddepth" in fmt and "32fc1" in fmt:
        _, quant_a, quant_b = struct.unpack("<iff", image.data[:_DEPTH_HEADER])
        raw = pixels.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.float32(quant_a) / (raw - np.float32(quant_b))
        depth[(pixels == 0) | ~np.isfinite(depth) | (depth <= 0)] = 0.0
        return depth.astype(np.float32)
    return pixels.astype(np.float32) / np.float32(depth_scale)


def _payload(image: CompressedImage) -> bytes:
    """The PNG/JPEG bytes: compressedDepth images carry a 12-byte config header before the PNG."""
    data = image.data
    if "compresseddepth" in image.format.lower() and data[_DEPTH_HEADER : _DEPTH_HEADER + 8] == _PNG:
        return data[_DEPTH_HEADER:]
    return data


def _rows(image: RawImage, bpp: int, dtype: np.dtype) -> np.ndarray:
    """(H, W) (or (H, W * channels)) array of ``dtype`` from the image rows, dropping row padding."""
    step = image.step or image.width * bpp
    rows = np.frombuffer(image.data, dtype=np.uint8, count=step * image.height).reshape(image.height, step)
    used = np.ascontiguousarray(rows[:, : image.width * bpp])
    out = used.view(dtype)
    return out.reshape(image.height, -1) if dtype.itemsize == 1 else out.reshape(image.height, image.width)


def _bgr_to_rgb(pixels: np.ndarray) -> np.ndarray:
    if pixels.dtype == np.uint16:
        pixels = (pixels / 257).astype(np.uint8)
    elif pixels.dtype != np.uint8:
        raise ValueError(f"colour image decodes to {pixels.dtype}, expected 8-bit")
    if pixels.ndim == 2:
        return cv2.cvtColor(pixels, cv2.COLOR_GRAY2RGB)
    if pixels.shape[2] == 4:
        return cv2.cvtColor(pixels, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(pixels, cv2.COLOR_BGR2RGB)


def seconds(stamps_ns: np.ndarray) -> np.ndarray:
    """float64 seconds from int64 nanoseconds (whole seconds plus the fraction, so a stamp written by
    ``split_seconds`` reads back as the same float for Unix-epoch times)."""
    whole, nanos = np.divmod(np.asarray(stamps_ns, dtype=np.int64), 1_000_000_000)
    return whole.astype(np.float64) + nanos.astype(np.float64) * 1e-9


def split_seconds(t: float) -> tuple[int, int]:
    """(sec, nanosec) of a time in float seconds (nanosec in [0, 1e9))."""
    whole = int(np.floor(t))
    nanos = int(round((t - whole) * 1e9))
    if nanos >= 1_000_000_000:
        whole, nanos = whole + 1, nanos - 1_000_000_000
    return whole, nanos


def calibration_dict(calibration: Calibration) -> dict[str, Any]:
    """JSON-friendly form of a calibration (for the index cache)."""
    return {
        "width": calibration.width,
        "height": calibration.height,
        "K": list(calibration.K),
        "D": list(calibration.D),
        "model": calibration.model,
    }
