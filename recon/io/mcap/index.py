"""An index of an MCAP recording, built once by one pass over the file.

The index holds, for every message on an image topic, where its payload lies (file, chunk record offset,
offset and length in the chunk's uncompressed records; or an absolute file offset for uncompressed and
unchunked messages), its log time and its header stamp; the first camera calibration of every calibration
topic; and every transform (TF / Foxglove FrameTransform) as arrays. Frames are then read at random by
``recon.io.mcap.fetch.MessageFetcher``: seek to the chunk, decompress it (the last few are kept), slice
the payload out. Memory stays bounded by a few chunks however long the recording is.

The pass uses the summary section's chunk indexes where the file has them (reading only the chunks that
hold topics recon reads) and otherwise walks the file record by record, which also finds truncation.
Undecodable messages on the topics recon reads are skipped and counted per topic (``TopicInfo.skipped``).
``recon.io.mcap.cache`` keeps built indexes on disk.
"""

from __future__ import annotations

import io
import logging
import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.io.mcap.messages import (
    CALIBRATION,
    COMPRESSED,
    RAW,
    CompressedImage,
    RawImage,
    calibration_dict,
    compressed_role,
    decode_compressed,
    image_problem,
    make_decoder,
    normalise,
    raw_role,
    schema_kind,
)
from recon.io.mcap.records import (
    CHANNEL,
    CHUNK,
    FOOTER,
    MAGIC,
    MESSAGE,
    METADATA,
    RECORD,
    SCHEMA,
    Summary,
    decompress,
    parse_chunk,
    read_record_at,
    read_summary,
    walk_records,
)

logger = logging.getLogger(__name__)

_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MESSAGE_FIELDS = ("topic", "file", "chunk", "offset", "length", "log_time", "stamp")
_TRUNCATED_HINT = "a recording cut short? `mcap recover` can often repair it"


@dataclass
class TopicInfo:
    """One topic of the recording and what the index pass learnt about it.

    kind: ``raw`` / ``compressed`` / ``calibration`` / ``transform``, or "" for topics recon does not read.
    role: ``color`` or ``depth`` for image topics (from the first decodable message). count: messages read;
    skipped: of those, undecodable ones (``problem`` says why the first was). detail: encoding or format.
    width, height: image size in pixels. calibration: the first calibration (K, D, model, width, height).
    """

    name: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    schema_data: bytes = field(repr=False)
    kind: str = ""
    count: int = 0
    skipped: int = 0
    problem: str = ""
    role: str = ""
    detail: str = ""
    width: int = 0
    height: int = 0
    calibration: dict[str, Any] | None = None

    @property
    def usable(self) -> int:
        """Messages that passed the index pass's checks."""
        return self.count - self.skipped

    def describe(self) -> str:
        """``/topic (schema, detail, WxH, N messages)`` for error messages."""
        parts = [self.schema_name or "no schema"]
        if self.detail:
            parts.append(self.detail)
        if self.width:
            parts.append(f"{self.width}x{self.height}")
        if self.kind:
            parts.append(f"{self.count} messages")
        return f"{self.name} ({', '.join(parts)})"


@dataclass
class McapIndex:
    """What ``build_index`` found. messages: arrays (M,) over image messages (``_MESSAGE_FIELDS``; times in
    ns); transforms: arrays over every transform (stamp ns, parent/child indices into ``frames``, static,
    translation (N, 3) m, rotation (N, 4) quaternion x y z w)."""

    files: list[dict[str, Any]]
    topics: list[TopicInfo]
    messages: dict[str, np.ndarray]
    frames: list[str]
    transforms: dict[str, np.ndarray]
    metadata: dict[str, dict[str, str]]

    def topic(self, name: str) -> TopicInfo | None:
        return next((t for t in self.topics if t.name == name), None)

    def topic_messages(self, name: str) -> dict[str, np.ndarray]:
        """The messages of one topic, sorted by header stamp (``_MESSAGE_FIELDS`` arrays)."""
        number = next(k for k, t in enumerate(self.topics) if t.name == name)
        rows = np.flatnonzero(self.messages["topic"] == number)
        rows = rows[np.argsort(self.messages["stamp"][rows], kind="stable")]
        return {key: values[rows] for key, values in self.messages.items()}


def fingerprint(files: list[Path]) -> list[dict[str, Any]]:
    """Name, size and modification time (ns) of every file: the index is valid while these hold."""
    out = []
    for path in files:
        stat = Path(path).stat()
        out.append({"name": str(Path(path).resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns})
    return out


def build_index(files: list[Path], current: list[dict[str, Any]] | None = None) -> McapIndex:
    """One pass over ``files`` (the parts of one recording, in order); InputError for truncated or corrupt
    files, naming the file."""
    scanner = _Scanner()
    for number, path in enumerate(files):
        scanner.scan_file(number, Path(path))
    return scanner.result(current if current is not None else fingerprint(files))


class _Scanner:
    """Collects topics, message locations, calibrations and transforms while walking the files."""

    def __init__(self) -> None:
        self.topics: list[TopicInfo] = []
        self.topic_ids: dict[str, int] = {}
        self.decoders: dict[int, Callable[[bytes], Any] | None] = {}
        self.rows: list[tuple[int, int, int, int, int, int, int]] = []
        self.tf_rows: list[tuple[int, int, int, bool, tuple[float, ...], tuple[float, ...]]] = []
        self.frames: dict[str, int] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.schemas: dict[tuple[int, int], Any] = {}
        self.channels: dict[tuple[int, int], int] = {}

    # ---- files

    def scan_file(self, number: int, path: Path) -> None:
        try:
            with open(path, "rb") as stream:
                size = os.fstat(stream.fileno()).st_size
                if stream.read(8) != MAGIC:
                    raise InputError(path, "not an MCAP file (it does not start with the MCAP magic bytes)")
                summary = read_summary(stream, size, path)
                if summary is not None:
                    self._scan_indexed(stream, number, path, summary)
                else:
                    stream.seek(8)
                    self._scan_linear(stream, number, path, size)
        except OSError as exc:
            raise InputError(path, f"cannot read ({exc.strerror or exc})") from None

    def _scan_indexed(self, stream: Any, number: int, path: Path, summary: Summary) -> None:
        for schema in summary.schemas:
            self.schemas[(number, schema.id)] = schema
        for channel in summary.channels:
            self._channel(number, channel)
        wanted = {cid for (f, cid), t in self.channels.items() if f == number and self.topics[t].kind}
        for offset in summary.metadata_offsets:
            body = read_record_at(stream, offset, path, METADATA)
            self._metadata(body, path)
        for chunk in sorted(summary.chunks, key=lambda c: c.chunk_start_offset):
            if chunk.message_index_offsets and not wanted & set(chunk.message_index_offsets):
                continue
            body = read_record_at(stream, chunk.chunk_start_offset, path, CHUNK)
            self._chunk(number, path, chunk.chunk_start_offset, body)

    def _scan_linear(self, stream: Any, number: int, path: Path, size: int) -> None:
        position = 8
        while True:
            head = stream.read(9)
            if len(head) < 9:
                problem = f"truncated MCAP: no footer, the data ends at byte {position} ({_TRUNCATED_HINT})"
                raise InputError(path, problem)
            opcode, length = RECORD.unpack(head)
            end = position + 9 + length
            if end > size:
                raise InputError(
                    path,
                    f"truncated or corrupt MCAP: the record at byte {position} runs past the end of the file "
                    f"({_TRUNCATED_HINT})",
                )
            if opcode == FOOTER:
                stream.seek(end)
                if stream.read(8) != MAGIC:
                    raise InputError(path, f"truncated MCAP: the closing magic bytes are missing ({_TRUNCATED_HINT})")
                return
            if opcode in (SCHEMA, CHANNEL, METADATA, CHUNK, MESSAGE):
                body = stream.read(length)
                self._record(number, path, opcode, body, position)
            else:
                stream.seek(end)
            position = end

    def _record(self, number: int, path: Path, opcode: int, body: bytes, position: int) -> None:
        """A top-level record: ``position`` is the byte offset of its opcode in the file."""
        if opcode == CHUNK:
            self._chunk(number, path, position, body)
        elif opcode == MESSAGE:
            self._message(number, body, -1, position + 9, path)
        elif opcode == METADATA:
            self._metadata(body, path)
        else:
            self._schema_or_channel(number, opcode, body, path)

    # ---- records

    def _schema_or_channel(self, number: int, opcode: int, body: bytes, path: Path) -> None:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        try:
            record = (Schema if opcode == SCHEMA else Channel).read(ReadDataStream(io.BytesIO(body)))
        except Exception as exc:  # mcap raises struct, Unicode and EOF errors
            what = "schema" if opcode == SCHEMA else "channel"
            raise InputError(path, f"corrupt MCAP: unreadable {what} record ({exc})") from None
        if opcode == SCHEMA:
            self.schemas[(number, record.id)] = record
        else:
            self._channel(number, record)

    def _channel(self, number: int, channel: Any) -> None:
        if (number, channel.id) in self.channels:
            return
        topic = self.topic_ids.get(channel.topic)
        if topic is None:
            schema = self.schemas.get((number, channel.schema_id))
            name, encoding, data = (schema.name, schema.encoding, schema.data) if schema else ("", "", b"")
            kind = schema_kind(name, encoding, channel.message_encoding) or ""
            info = TopicInfo(channel.topic, name, encoding, channel.message_encoding, bytes(data), kind=kind)
            topic = self.topic_ids[channel.topic] = len(self.topics)
            self.topics.append(info)
        self.channels[(number, channel.id)] = topic

    def _metadata(self, body: bytes, path: Path) -> None:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Metadata

        try:
            record = Metadata.read(ReadDataStream(io.BytesIO(body)))
        except Exception as exc:
            raise InputError(path, f"corrupt MCAP: unreadable metadata record ({exc})") from None
        self.metadata[record.name] = dict(record.metadata)

    def _chunk(self, number: int, path: Path, position: int, body: bytes) -> None:
        """A chunk record whose opcode is at byte ``position``: walk its records."""
        try:
            compression, size, crc, start, records = parse_chunk(body)
            data = decompress(compression, records, size)
        except (ValueError, struct.error, RuntimeError) as exc:
            raise InputError(path, f"corrupt MCAP: chunk at byte {position} does not decompress ({exc})") from None
        if crc and zlib.crc32(data) != crc:
            raise InputError(path, f"corrupt MCAP: chunk at byte {position} fails its CRC check")
        # Uncompressed chunks are read in place later: store absolute file offsets for them.
        chunk, base = (-1, position + 9 + start) if compression == "" else (position, 0)
        view = memoryview(data)
        for opcode, offset, length in walk_records(data, path, position):
            if opcode == MESSAGE:
                self._message(number, view[offset : offset + length], chunk, base + offset, path)
            elif opcode in (SCHEMA, CHANNEL):
                self._schema_or_channel(number, opcode, bytes(view[offset : offset + length]), path)

    def _message(self, number: int, body: bytes | memoryview, chunk: int, offset: int, path: Path) -> None:
        """A message record body at ``offset`` (in the chunk's records, or in the file when chunk < 0)."""
        if len(body) < _MESSAGE_HEAD.size:
            raise InputError(path, f"corrupt MCAP: message record of {len(body)} bytes")
        channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(body)
        topic = self.channels.get((number, channel_id))
        if topic is None or not self.topics[topic].kind:
            return
        info = self.topics[topic]
        info.count += 1
        payload = bytes(body[_MESSAGE_HEAD.size :])
        decoded = self._decode(topic, payload)
        if isinstance(decoded, str):
            self._skip(info, decoded)
        elif info.kind in (RAW, COMPRESSED):
            self._image(topic, decoded, (number, chunk, offset + _MESSAGE_HEAD.size, len(payload), log_time))
        elif info.kind == CALIBRATION:
            if info.calibration is None:
                info.calibration = calibration_dict(decoded)
        else:
            self._transforms(info, decoded)

    def _decode(self, topic: int, payload: bytes) -> Any:
        """The normalised message, or a string saying why it cannot be decoded."""
        info = self.topics[topic]
        if topic not in self.decoders:
            try:
                self.decoders[topic] = make_decoder(
                    info.schema_name, info.schema_encoding, info.schema_data, info.message_encoding
                )
            except Exception as exc:  # schema parsers raise many kinds
                self.decoders[topic] = None
                info.problem = f"its {info.schema_encoding} schema {info.schema_name} is unusable ({exc})"
        decoder = self.decoders[topic]
        if decoder is None:
            return info.problem
        try:
            return normalise(info.kind, decoder(payload))
        except Exception as exc:  # CDR, protobuf and JSON decoders raise many kinds
            return f"undecodable {info.schema_name} message ({type(exc).__name__}: {exc})"

    def _skip(self, info: TopicInfo, problem: str) -> None:
        info.skipped += 1
        if not info.problem:
            info.problem = problem

    def _image(self, topic: int, image: RawImage | CompressedImage, where: tuple[int, int, int, int, int]) -> None:
        info = self.topics[topic]
        problem = image_problem(image)
        if not problem and not info.role:
            problem = self._learn_image(info, image)
        if problem:
            self._skip(info, problem)
            return
        number, chunk, offset, length, log_time = where
        self.rows.append((topic, number, chunk, offset, length, log_time, image.stamp_ns))

    def _learn_image(self, info: TopicInfo, image: RawImage | CompressedImage) -> str:
        """Role, encoding and size from the first good image of a topic; a problem string if it fails."""
        if isinstance(image, RawImage):
            info.role, info.detail = raw_role(image), image.encoding
            info.width, info.height = image.width, image.height
            return ""
        try:
            pixels = decode_compressed(image)
        except ValueError as exc:
            return str(exc)
        info.role, info.detail = compressed_role(image, pixels), image.format
        info.width, info.height = int(pixels.shape[1]), int(pixels.shape[0])
        return ""

    def _transforms(self, info: TopicInfo, transforms: list[Any]) -> None:
        static = info.name.rstrip("/").endswith("tf_static")
        for t in transforms:
            if not np.isfinite([*t.translation, *t.rotation]).all() or np.linalg.norm(t.rotation) < 1e-9:
                self._skip(info, f"transform {t.parent} -> {t.child} is not a valid pose")
                continue
            parent = self.frames.setdefault(t.parent, len(self.frames))
            child = self.frames.setdefault(t.child, len(self.frames))
            self.tf_rows.append((t.stamp_ns, parent, child, static, t.translation, t.rotation))

    # ---- result

    def result(self, files: list[dict[str, Any]]) -> McapIndex:
        rows = np.array(self.rows, dtype=np.int64).reshape(-1, len(_MESSAGE_FIELDS))
        messages = {name: rows[:, k].copy() for k, name in enumerate(_MESSAGE_FIELDS)}
        tf = self.tf_rows
        transforms = {
            "stamp": np.array([r[0] for r in tf], dtype=np.int64),
            "parent": np.array([r[1] for r in tf], dtype=np.int32),
            "child": np.array([r[2] for r in tf], dtype=np.int32),
            "static": np.array([r[3] for r in tf], dtype=bool),
            "translation": np.array([r[4] for r in tf], dtype=np.float64).reshape(-1, 3),
            "rotation": np.array([r[5] for r in tf], dtype=np.float64).reshape(-1, 4),
        }
        return McapIndex(files, self.topics, messages, list(self.frames), transforms, self.metadata)
