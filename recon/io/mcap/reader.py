"""MCAP recordings: ROS 2 bags (a ``.mcap`` file, or a rosbag2 folder of them) and Foxglove recordings.

Read: one colour image topic, one depth image topic, camera calibration, and optionally a camera pose
from the transforms. Message types (see ``recon.io.mcap.messages``):

- images: ROS 2 ``sensor_msgs/msg/Image`` (colour rgb8, bgr8, rgba8, bgra8, mono8; depth 16UC1 / mono16
  in millimetres (``depth_scale``, default 1000 units per metre), 32FC1 in metres with NaN/0 invalid),
  ``sensor_msgs/msg/CompressedImage`` (jpeg / png colour; 16-bit png depth; ``compressedDepth`` png: a PNG
  after its 12-byte config header), Foxglove ``foxglove.RawImage`` / ``foxglove.CompressedImage``
  (protobuf or JSON);
- calibration: ``sensor_msgs/msg/CameraInfo`` / ``foxglove.CameraCalibration`` (K, D, width, height;
  the first message is used);
- poses: ``tf2_msgs/msg/TFMessage`` (``/tf``, ``/tf_static``), ``foxglove.FrameTransform(s)``.

Topics are found by message type: exactly one colour and one depth topic (mono8 colour only where no
true-colour topic exists), and the calibration topic beside the colour topic (same namespace) when there
are several; anything ambiguous is an InputError listing the candidates. Colour and depth pair by header
stamp, one to one, closest first, within ``max_dt``. A sequence frame is a paired colour message, at its
header stamp (log time where a topic's stamps are all zero); ``frame_ids`` count colour messages.

Frames decode lazily from an index built once per recording (``recon.io.mcap.index``, cached in
``.recon-index/`` beside it by ``recon.io.mcap.cache``) so any frame is read by seeking to its chunk:
memory stays bounded however long the recording. Messages that do not decode are skipped and counted: a
warning gives the count per topic and ``sequence.skipped_messages`` (an attribute set on the returned
sequence, lost by ``select``) the total on the topics used.

Ground truth: with ``pose_frame`` (the camera's optical frame: x right, y down, z forward) the pose
``T_world_cam`` is composed along the transforms from ``world_frame`` (default: the root of
``pose_frame``'s tree) and interpolated to the frame stamps (see ``recon.io.mcap.tf``). Recordings
written by ``recon convert`` name their frames in a ``recon`` metadata record, used when no option is given.

Options: ``intrinsics``, ``depth_scale`` (16-bit depth; default 1000), ``color_topic``, ``depth_topic``,
``camera_info_topic`` ("" = auto), ``max_dt`` (0.02 s), ``pose_frame``, ``world_frame`` ("" = none /
root), ``gt_tolerance`` (0.02 s), ``gt_max_gap`` (0.1 s), ``index_dir`` (where the index is cached).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from recon.errors import ConfigError, InputError
from recon.io.mcap.loader import McapFrameLoader, TopicStream
from recon.io.mcap.records import MAGIC
from recon.io.mcap.topics import choose_calibration_topic, choose_image_topic, recorded_intrinsics
from recon.io.readers.files import natural_sorted
from recon.io.readers.intrinsics import resolve_intrinsics
from recon.io.readers.options import COMMON_OPTIONS, check_options, positive_seconds, resolve_depth_scale
from recon.types import Intrinsics, Sequence, Trajectory

if TYPE_CHECKING:
    from recon.io.mcap.index import McapIndex, TopicInfo

logger = logging.getLogger(__name__)

DEPTH_SCALE = 1000.0
"""16-bit depth images (16UC1, mono16, 16-bit PNG) hold millimetres."""
METADATA_NAME = "recon"
"""Name of the metadata record ``recon convert`` writes: pose_frame, world_frame and the topics."""
_OPTIONS = (
    *COMMON_OPTIONS,
    "color_topic",
    "depth_topic",
    "camera_info_topic",
    "max_dt",
    "pose_frame",
    "world_frame",
    "gt_tolerance",
    "gt_max_gap",
    "index_dir",
)
_INSTALL_HINT = "reading MCAP needs the mcap extra: pip install 'recon[mcap]'"


class McapReader:
    """``SequenceReader`` for MCAP files and rosbag2 folders of MCAP files."""

    name = "mcap"

    def can_read(self, path: Path) -> bool:
        """A file starting with the MCAP magic bytes (or named .mcap), or a rosbag2 folder with .mcap files."""
        path = Path(path)
        if path.is_file():
            if path.suffix.lower() == ".mcap":
                return True
            try:
                with open(path, "rb") as stream:
                    return stream.read(len(MAGIC)) == MAGIC
            except OSError:
                return False
        if path.is_dir() and (path / "metadata.yaml").is_file():
            return any(p.suffix.lower() == ".mcap" for p in path.iterdir())
        return False

    def open(self, path: Path, **options: Any) -> Sequence:
        """Open an MCAP recording lazily; see the module docstring for the options."""
        check_options(self.name, options, _OPTIONS)
        path = Path(path)
        _require_mcap(path)
        from recon.io.mcap.cache import load_or_build

        index, _ = load_or_build(path, recording_files(path), options.get("index_dir") or None)
        return _SequenceBuilder(path, index, options).build()


READER = McapReader()


def recording_files(path: Path) -> list[Path]:
    """The MCAP files of a recording: the file itself, or a rosbag2 folder's files in order."""
    path = Path(path)
    if path.is_file():
        return [path]
    listed = _listed_files(path / "metadata.yaml")
    if listed:
        files = [path / name for name in listed]
        for file in files:
            if file.suffix.lower() != ".mcap":
                raise InputError(path / "metadata.yaml", f"lists {file.name}: recon reads MCAP bags only")
            if not file.is_file():
                raise InputError(path / "metadata.yaml", f"lists {file.name}, which does not exist")
        return files
    files = natural_sorted(p for p in path.glob("*.mcap") if p.is_file())
    if not files:
        raise InputError(path, "rosbag2 folder without .mcap files")
    return files


def _listed_files(metadata: Path) -> list[str]:
    """``relative_file_paths`` of a rosbag2 metadata.yaml ([] when it cannot be read)."""
    import yaml

    try:
        info = yaml.safe_load(metadata.read_text(encoding="utf-8")) or {}
        names = info["rosbag2_bagfile_information"]["relative_file_paths"]
        return [str(Path(name).name) for name in names]
    except (OSError, yaml.YAMLError, KeyError, TypeError, UnicodeDecodeError):
        logger.debug("%s: no usable relative_file_paths; taking every .mcap in the folder", metadata)
        return []


def _require_mcap(path: Path) -> None:
    try:
        import mcap  # noqa: F401
        import mcap_ros2  # noqa: F401
    except ImportError:
        raise InputError(path, _INSTALL_HINT) from None


# -------------------------------------------------------------------------------------------- building


class _SequenceBuilder:
    """Turns an index and the options into a ``Sequence`` (one small step per method)."""

    def __init__(self, path: Path, index: McapIndex, options: dict[str, Any]) -> None:
        self.path, self.index, self.options = path, index, options
        self.metadata = index.metadata.get(METADATA_NAME, {})

    def build(self) -> Sequence:
        color = choose_image_topic(self.index, "color", self._text("color_topic"), self.path)
        depth = choose_image_topic(self.index, "depth", self._text("depth_topic"), self.path)
        color_rows, color_times = self._frames(color)
        depth_rows, depth_times = self._frames(depth)
        ci, di = self._pair(color, color_times, depth, depth_times)
        size = self._size(color, depth)
        timestamps = color_times[ci]
        calibration = self._calibration(color)
        loader = McapFrameLoader(
            self.path,
            tuple(f["name"] for f in self.index.files),
            _stream(color, color_rows, ci),
            _stream(depth, depth_rows, di),
            resolve_depth_scale(self.options.get("depth_scale"), DEPTH_SCALE),
            size,
        )
        ground_truth, gt_index = self._ground_truth(timestamps)
        sequence = Sequence(
            name=self.path.stem if self.path.is_file() else self.path.name,
            format=READER.name,
            intrinsics=self._intrinsics(calibration, size),
            timestamps=timestamps,
            load=loader,
            ground_truth=ground_truth,
            ground_truth_index=gt_index,
            source=str(self.path),
            frame_ids=ci.astype(np.int64),
        )
        sequence.skipped_messages = self._report_skipped([color, depth, calibration])  # type: ignore[attr-defined]
        _probe(sequence, self.path)
        return sequence

    def _pair(
        self, color: TopicInfo, color_times: np.ndarray, depth: TopicInfo, depth_times: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(colour rows, depth rows) of the pairs: by stamp, one to one, closest first, within max_dt."""
        from recon.io.readers.tum import associate

        max_dt = positive_seconds(self.options, "max_dt", 0.02)
        pairs = associate(color_times, depth_times, max_dt)
        if len(pairs) == 0:
            raise InputError(self.path, _never_pair(color.name, color_times, depth.name, depth_times, max_dt))
        if len(pairs) < len(color_times):
            dropped = len(color_times) - len(pairs)
            logger.info(
                "%s: %d of %d colour frames have no depth within %g s; dropped",
                self.path,
                dropped,
                len(color_times),
                max_dt,
            )
        return pairs[:, 0], pairs[:, 1]

    def _size(self, color: TopicInfo, depth: TopicInfo) -> tuple[int, int]:
        """(width, height) shared by colour and depth; InputError when depth is not registered to colour."""
        if (color.width, color.height) != (depth.width, depth.height):
            raise InputError(
                self.path,
                f"colour {color.name} is {color.width}x{color.height} but depth {depth.name} is "
                f"{depth.width}x{depth.height}; recon needs depth registered to colour (an aligned depth topic)",
            )
        return color.width, color.height

    def _calibration(self, color: TopicInfo) -> TopicInfo | None:
        """The calibration topic (None when the recording has none or intrinsics are passed)."""
        value = self.options.get("intrinsics")
        if value is not None and not (isinstance(value, str) and not value.strip()):
            return None
        return choose_calibration_topic(self.index, self._text("camera_info_topic"), color, self.path)

    def _intrinsics(self, calibration: TopicInfo | None, size: tuple[int, int]) -> Intrinsics:
        return resolve_intrinsics(
            self.options.get("intrinsics"),
            lambda size: recorded_intrinsics(calibration, size, self.path),
            size,
            self.path,
            "no camera info topic (sensor_msgs/msg/CameraInfo or foxglove.CameraCalibration)",
        )

    def _text(self, key: str) -> str:
        value = self.options.get(key)
        return "" if value is None else str(value).strip()

    def _frames(self, topic: TopicInfo) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The topic's message rows and their times (s), sorted, one message per distinct stamp."""
        from recon.io.mcap.messages import seconds

        rows = self.index.topic_messages(topic.name)
        stamps = rows["stamp"]
        if not stamps.any():
            logger.info("%s: %s has no header stamps; using log times", self.path, topic.name)
            order = np.argsort(rows["log_time"], kind="stable")
            rows = {k: v[order] for k, v in rows.items()}
            stamps = rows["log_time"]
        keep = np.concatenate([[True], np.diff(stamps) > 0])
        if not keep.all():
            logger.warning(
                "%s: %s has %d messages with a repeated stamp; keeping the first of each",
                self.path,
                topic.name,
                int((~keep).sum()),
            )
        rows = {k: v[keep] for k, v in rows.items()}
        return rows, seconds(stamps[keep])

    def _ground_truth(self, timestamps: np.ndarray) -> tuple[Trajectory | None, np.ndarray | None]:
        pose_frame = self._text("pose_frame")
        world_frame = self._text("world_frame")
        if not pose_frame and self.metadata.get("pose_frame"):
            pose_frame, world_frame = self.metadata["pose_frame"], world_frame or self.metadata.get("world_frame", "")
        if not pose_frame:
            if world_frame:
                raise ConfigError("world_frame is set but pose_frame is not: name the camera's frame in pose_frame")
            return None, None
        from recon.io.mcap.tf import camera_poses

        poses, valid = camera_poses(
            self.index.transforms,
            self.index.frames,
            timestamps,
            pose_frame,
            world_frame,
            positive_seconds(self.options, "gt_tolerance", 0.02),
            positive_seconds(self.options, "gt_max_gap", 0.1),
            self.path,
        )
        index = np.flatnonzero(valid)
        if len(index) < len(timestamps):
            logger.info(
                "%s: %d of %d frames have no pose of %s",
                self.path,
                len(timestamps) - len(index),
                len(timestamps),
                pose_frame,
            )
        if len(index) == 0:
            return None, None
        return Trajectory(timestamps[index], poses[index]), index.astype(np.int64)

    def _report_skipped(self, topics: list[TopicInfo | None]) -> int:
        from recon.io.mcap.messages import TRANSFORM

        used = [t for t in topics if t is not None]
        if self.index.transforms["stamp"].size and (self._text("pose_frame") or self.metadata.get("pose_frame")):
            used += [t for t in self.index.topics if t.kind == TRANSFORM]
        skipped = [t for t in used if t.skipped]
        total = sum(t.skipped for t in skipped)
        if total:
            detail = "; ".join(f"{t.name}: {t.skipped} of {t.count}, first: {t.problem}" for t in skipped)
            logger.warning("%s: skipped %d undecodable messages (%s)", self.path, total, detail)
        return total


def _stream(topic: TopicInfo, rows: dict[str, np.ndarray], picks: np.ndarray) -> TopicStream:
    return TopicStream(
        topic=topic.name,
        kind=topic.kind,
        schema_name=topic.schema_name,
        schema_encoding=topic.schema_encoding,
        schema_data=topic.schema_data,
        message_encoding=topic.message_encoding,
        file=rows["file"][picks],
        chunk=rows["chunk"][picks],
        offset=rows["offset"][picks],
        length=rows["length"][picks],
        log_time=rows["log_time"][picks],
    )


def _never_pair(color: str, color_times: np.ndarray, depth: str, depth_times: np.ndarray, max_dt: float) -> str:
    nearest = np.clip(np.searchsorted(depth_times, color_times), 1, max(len(depth_times) - 1, 1))
    gaps = (
        np.minimum(np.abs(color_times - depth_times[nearest - 1]), np.abs(color_times - depth_times[nearest]))
        if len(depth_times) > 1
        else np.abs(color_times - depth_times[0])
    )
    return (
        f"colour {color} ({len(color_times)} images) and depth {depth} ({len(depth_times)} images) never pair "
        f"within max_dt={max_dt:g} s (closest stamps {float(gaps.min()):.3g} s apart)"
    )


def _probe(sequence: Sequence, path: Path) -> None:
    """Decode frame 0 so that a bad recording fails at open; warn when its depth looks mis-scaled."""
    _, depth = sequence.load(0)
    valid = depth[depth > 0]
    if valid.size == 0:
        logger.warning("%s: the first depth image has no valid pixels", path)
        return
    median = float(np.median(valid))
    if not 0.1 <= median <= 20.0:
        logger.warning("%s: median depth %.3g m in the first frame; is depth_scale right?", path, median)
