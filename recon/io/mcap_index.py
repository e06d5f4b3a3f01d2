"""An index of an MCAP recording, built once by one pass over the file and cached beside it.

The index holds, for every message on an image topic, where its payload lies (file, chunk record offset,
offset and length in the chunk's uncompressed records; or an absolute file offset for uncompressed and
unchunked messages), its log time and its header stamp; the first camera calibration of every calibration
topic; and every transform (TF / Foxglove FrameTransform) as arrays. Frames are then read at random by
``MessageFetcher``: seek to the chunk, decompress it (the last few are kept), slice the payload out.
Memory stays bounded by a few chunks however long the recording is.

The pass uses the summary section's chunk indexes where the file has them (reading only the chunks that
hold topics recon reads) and otherwise walks the file record by record, which also finds truncation.
Undecodable messages on the topics recon reads are skipped and counted per topic (``TopicInfo.skipped``).

Cache: ``<recording>.parent/.recon-index/<name>.index.npz``, else (not writable) ``~/.cache/recon`` (or
``$XDG_CACHE_HOME/recon``), or the ``index_dir`` the caller names. A cached index is used only while every
file of the recording has the size and modification time it had when indexed.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import logging
import os
import struct
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from recon.errors import InputError
from recon.io.atomic import atomic_write_bytes
from recon.io.mcap_messages import (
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

logger = logging.getLogger(__name__)

INDEX_VERSION = 1
MAGIC = b"\x89MCAP0\r\n"

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_CHUNK_INDEX, _METADATA, _METADATA_INDEX = 0x08, 0x0C, 0x0D
_RECORD = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER_SIZE = 9 + 20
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


# ----------------------------------------------------------------------------------------------- caching


def fingerprint(files: list[Path]) -> list[dict[str, Any]]:
    """Name, size and modification time (ns) of every file: the index is valid while these hold."""
    out = []
    for path in files:
        stat = Path(path).stat()
        out.append({"name": str(Path(path).resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns})
    return out


def index_locations(recording: Path, index_dir: str | os.PathLike | None = None) -> list[Path]:
    """Where the index of ``recording`` is looked for, in order (and written, first writable one)."""
    recording = Path(recording).resolve()
    digest = hashlib.sha1(str(recording).encode()).hexdigest()[:12]
    hashed = f"{recording.name}-{digest}.index.npz"
    if index_dir:
        return [Path(index_dir).expanduser() / hashed]
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "recon"
    return [recording.parent / ".recon-index" / f"{recording.name}.index.npz", cache / hashed]


def load_or_build(
    recording: Path, files: list[Path], index_dir: str | os.PathLike | None = None
) -> tuple[McapIndex, Path | None]:
    """The index of ``files`` (one recording): from the cache when still valid, else built and cached.

    Returns (index, the cache file used or written; None when none could be written).
    """
    current = fingerprint(files)
    locations = index_locations(recording, index_dir)
    for location in locations:
        cached = load_index(location, current)
        if cached is not None:
            logger.debug("%s: using the index %s", recording, location)
            return cached, location
    logger.info("%s: indexing (once; cached for the next open)", recording)
    index = build_index(files, current)
    for location in locations:
        try:
            location.parent.mkdir(parents=True, exist_ok=True)
            save_index(index, location)
        except OSError as exc:
            logger.debug("cannot write the index to %s: %s", location, exc)
            continue
        return index, location
    logger.warning("%s: could not cache the index (tried %s)", recording, ", ".join(map(str, locations)))
    return index, None


def save_index(index: McapIndex, path: Path) -> None:
    """Write ``index`` to ``path`` (.npz) atomically."""
    meta = {
        "version": INDEX_VERSION,
        "files": index.files,
        "topics": [_topic_json(t) for t in index.topics],
        "frames": index.frames,
        "metadata": index.metadata,
    }
    arrays = {f"msg_{k}": v for k, v in index.messages.items()}
    arrays.update({f"tf_{k}": v for k, v in index.transforms.items()})
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode("utf-8"), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def load_index(path: Path, current: list[dict[str, Any]]) -> McapIndex | None:
    """The index cached at ``path`` if it exists, is readable, of this version and matches ``current``."""
    if not Path(path).is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(bytes(data["meta"]).decode("utf-8"))
            if meta.get("version") != INDEX_VERSION or meta.get("files") != current:
                logger.debug("%s: stale index (the recording changed)", path)
                return None
            messages = {k[4:]: data[k] for k in data.files if k.startswith("msg_")}
            transforms = {k[3:]: data[k] for k in data.files if k.startswith("tf_")}
    except Exception as exc:  # a damaged cache file of any kind: rebuild it
        logger.debug("%s: unreadable index (%s); rebuilding", path, exc)
        return None
    topics = [_topic_from_json(t) for t in meta["topics"]]
    return McapIndex(meta["files"], topics, messages, meta["frames"], transforms, meta["metadata"])


def _topic_json(topic: TopicInfo) -> dict[str, Any]:
    out = asdict(topic)
    out["schema_data"] = base64.b64encode(topic.schema_data).decode("ascii")
    return out


def _topic_from_json(values: dict[str, Any]) -> TopicInfo:
    values = dict(values)
    values["schema_data"] = base64.b64decode(values["schema_data"])
    return TopicInfo(**values)


# -------------------------------------------------------------------------------------------- the scan


def build_index(files: list[Path], current: list[dict[str, Any]] | None = None) -> McapIndex:
    """One pass over ``files`` (the parts of one recording, in order); InputError for truncated or corrupt
    files, naming the file."""
    scanner = _Scanner()
    for number, path in enumerate(files):
        scanner.scan_file(number, Path(path))
    return scanner.result(current if current is not None else fingerprint(files))


@dataclass
class _Summary:
    schemas: list[Any]
    channels: list[Any]
    chunks: list[Any]
    metadata_offsets: list[int]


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
                summary = _read_summary(stream, size, path)
                if summary is not None:
                    self._scan_indexed(stream, number, path, summary)
                else:
                    stream.seek(8)
                    self._scan_linear(stream, number, path, size)
        except OSError as exc:
            raise InputError(path, f"cannot read ({exc.strerror or exc})") from None

    def _scan_indexed(self, stream: Any, number: int, path: Path, summary: _Summary) -> None:
        for schema in summary.schemas:
            self.schemas[(number, schema.id)] = schema
        for channel in summary.channels:
            self._channel(number, channel)
        wanted = {cid for (f, cid), t in self.channels.items() if f == number and self.topics[t].kind}
        for offset in summary.metadata_offsets:
            body = _read_record_at(stream, offset, path, _METADATA)
            self._metadata(body, path)
        for chunk in sorted(summary.chunks, key=lambda c: c.chunk_start_offset):
            if chunk.message_index_offsets and not wanted & set(chunk.message_index_offsets):
                continue
            body = _read_record_at(stream, chunk.chunk_start_offset, path, _CHUNK)
            self._chunk(number, path, chunk.chunk_start_offset, body)

    def _scan_linear(self, stream: Any, number: int, path: Path, size: int) -> None:
        position = 8
        while True:
            head = stream.read(9)
            if len(head) < 9:
                problem = f"truncated MCAP: no footer, the data ends at byte {position} ({_TRUNCATED_HINT})"
                raise InputError(path, problem)
            opcode, length = _RECORD.unpack(head)
            end = position + 9 + length
            if end > size:
                raise InputError(
                    path,
                    f"truncated or corrupt MCAP: the record at byte {position} runs past the end of the file "
                    f"({_TRUNCATED_HINT})",
                )
            if opcode == _FOOTER:
                stream.seek(end)
                if stream.read(8) != MAGIC:
                    raise InputError(path, f"truncated MCAP: the closing magic bytes are missing ({_TRUNCATED_HINT})")
                return
            if opcode in (_SCHEMA, _CHANNEL, _METADATA, _CHUNK, _MESSAGE):
                body = stream.read(length)
                self._record(number, path, opcode, body, position)
            else:
                stream.seek(end)
            position = end

    def _record(self, number: int, path: Path, opcode: int, body: bytes, position: int) -> None:
        """A top-level record: ``position`` is the byte offset of its opcode in the file."""
        if opcode == _CHUNK:
            self._chunk(number, path, position, body)
        elif opcode == _MESSAGE:
            self._message(number, body, -1, position + 9, path)
        elif opcode == _METADATA:
            self._metadata(body, path)
        else:
            self._schema_or_channel(number, opcode, body, path)

    # ---- records

    def _schema_or_channel(self, number: int, opcode: int, body: bytes, path: Path) -> None:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        try:
            record = (Schema if opcode == _SCHEMA else Channel).read(ReadDataStream(io.BytesIO(body)))
        except Exception as exc:  # mcap raises struct, Unicode and EOF errors
            what = "schema" if opcode == _SCHEMA else "channel"
            raise InputError(path, f"corrupt MCAP: unreadable {what} record ({exc})") from None
        if opcode == _SCHEMA:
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
        for opcode, offset, length in _walk(data, path, position):
            if opcode == _MESSAGE:
                self._message(number, view[offset : offset + length], chunk, base + offset, path)
            elif opcode in (_SCHEMA, _CHANNEL):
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


# ------------------------------------------------------------------------------------------- low level


def _read_summary(stream: Any, size: int, path: Path) -> _Summary | None:
    """Schemas, channels and chunk indexes from the summary section; None without a usable one."""
    if size < 8 + _FOOTER_SIZE + 8:
        return None
    stream.seek(size - 8)
    if stream.read(8) != MAGIC:
        return None
    stream.seek(size - 8 - _FOOTER_SIZE)
    footer = stream.read(_FOOTER_SIZE)
    opcode, length = _RECORD.unpack_from(footer)
    if opcode != _FOOTER or length != 20:
        return None
    summary_start = struct.unpack_from("<Q", footer, 9)[0]
    end = size - 8 - _FOOTER_SIZE
    if summary_start == 0 or not 8 <= summary_start <= end:
        return None
    stream.seek(summary_start)
    data = stream.read(end - summary_start)
    try:
        summary = _parse_summary(data, path, summary_start)
    except InputError:
        return None  # a damaged summary: the linear walk decides whether the data section is usable
    return summary if summary.chunks else None


def _parse_summary(data: bytes, path: Path, position: int) -> _Summary:
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, ChunkIndex, MetadataIndex, Schema

    summary = _Summary([], [], [], [])
    readers = {_SCHEMA: Schema.read, _CHANNEL: Channel.read, _CHUNK_INDEX: ChunkIndex.read}
    for opcode, offset, length in _walk(data, path, position):
        if opcode in readers or opcode == _METADATA_INDEX:
            stream = ReadDataStream(io.BytesIO(data[offset : offset + length]))
            try:
                record = MetadataIndex.read(stream) if opcode == _METADATA_INDEX else readers[opcode](stream)
            except Exception as exc:
                raise InputError(path, f"corrupt summary record ({exc})") from None
            if opcode == _SCHEMA:
                summary.schemas.append(record)
            elif opcode == _CHANNEL:
                summary.channels.append(record)
            elif opcode == _CHUNK_INDEX:
                summary.chunks.append(record)
            else:
                summary.metadata_offsets.append(record.offset)
    return summary


def _walk(data: bytes, path: Path, position: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, body offset, body length) of each record in ``data`` (chunk records or a summary section)."""
    offset, size = 0, len(data)
    while offset < size:
        if offset + 9 > size:
            raise InputError(path, f"corrupt MCAP: a record inside the block at byte {position} is cut off")
        opcode, length = _RECORD.unpack_from(data, offset)
        if offset + 9 + length > size:
            raise InputError(path, f"corrupt MCAP: a record inside the block at byte {position} runs past its end")
        yield opcode, offset + 9, length
        offset += 9 + length


def _read_record_at(stream: Any, offset: int, path: Path, expected: int) -> bytes:
    """The body of the record whose opcode is at byte ``offset``; InputError unless it has opcode ``expected``."""
    stream.seek(offset)
    head = stream.read(9)
    if len(head) < 9 or _RECORD.unpack(head)[0] != expected:
        raise InputError(path, f"corrupt MCAP: the summary points at byte {offset}, which holds no such record")
    body = stream.read(_RECORD.unpack(head)[1])
    if len(body) < _RECORD.unpack(head)[1]:
        raise InputError(path, f"truncated MCAP: the record at byte {offset} runs past the end of the file")
    return body


def parse_chunk(body: bytes) -> tuple[str, int, int, int, bytes]:
    """(compression, uncompressed size, CRC, offset of the records in ``body``, compressed records)."""
    _, _, size, crc, name_length = struct.unpack_from("<QQQII", body)
    compression = body[32 : 32 + name_length].decode("utf-8")
    start = 32 + name_length + 8
    (records_length,) = struct.unpack_from("<Q", body, 32 + name_length)
    if start + records_length > len(body):
        raise ValueError("chunk records run past the chunk")
    return compression, size, crc, start, body[start : start + records_length]


def decompress(compression: str, data: bytes, size: int) -> bytes:
    """Uncompressed chunk records; ValueError for an unknown compression or corrupt data."""
    if compression == "":
        return data
    try:
        if compression == "lz4":
            import lz4.frame

            out = lz4.frame.decompress(data)
        elif compression == "zstd":
            out = _zstd(data, size)
        else:
            raise ValueError(f"unsupported chunk compression {compression!r} (supported: none, lz4, zstd)")
    except ValueError:
        raise
    except Exception as exc:  # lz4 / zstd raise their own error types
        raise ValueError(f"{compression}: {exc}") from None
    if len(out) != size:
        raise ValueError(f"{compression} chunk decompresses to {len(out)} bytes, its header says {size}")
    return out


def _zstd(data: bytes, size: int) -> bytes:
    try:
        import zstandard
    except ImportError:
        try:
            from compression import zstd  # Python 3.14
        except ImportError:
            from backports import zstd  # installed with rosbags
        return zstd.decompress(data)
    return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)


# ------------------------------------------------------------------------------------------ random access


class MessageFetcher:
    """Reads message payloads by index location, keeping the last ``cached_chunks`` decompressed chunks.

    Thread-safe (positional reads, a lock around the chunk cache) and picklable (files reopen lazily).
    """

    def __init__(self, files: tuple[str, ...], cached_chunks: int = 2) -> None:
        self.files = tuple(str(f) for f in files)
        self.cached_chunks = cached_chunks
        self._init()

    def _init(self) -> None:
        self._handles: dict[int, int] = {}
        self._chunks: OrderedDict[tuple[int, int], bytes] = OrderedDict()
        self._lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        return {"files": self.files, "cached_chunks": self.cached_chunks}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._init()

    def __del__(self) -> None:
        self.close()

    def close(self) -> None:
        for handle in getattr(self, "_handles", {}).values():
            os.close(handle)
        self._handles = {}

    def fetch(self, file: int, chunk: int, offset: int, length: int) -> bytes:
        """Payload bytes of one message; OSError / ValueError when the file changed since indexing."""
        if chunk < 0:
            return self._read(file, offset, length)
        data = self._chunk(file, chunk)
        if offset + length > len(data):
            raise ValueError(f"message at {offset} lies outside its chunk")
        return data[offset : offset + length]

    def _chunk(self, file: int, position: int) -> bytes:
        key = (file, position)
        with self._lock:
            if key in self._chunks:
                self._chunks.move_to_end(key)
                return self._chunks[key]
        opcode, length = _RECORD.unpack(self._read(file, position, 9))
        if opcode != _CHUNK:
            raise ValueError(f"no chunk at byte {position}")
        compression, size, _, _, records = parse_chunk(self._read(file, position + 9, length))
        data = decompress(compression, records, size)
        with self._lock:
            self._chunks[key] = data
            while len(self._chunks) > self.cached_chunks:
                self._chunks.popitem(last=False)
        return data

    def _read(self, file: int, offset: int, length: int) -> bytes:
        with self._lock:
            handle = self._handles.get(file)
            if handle is None:
                handle = self._handles[file] = os.open(self.files[file], os.O_RDONLY | getattr(os, "O_BINARY", 0))
        if hasattr(os, "pread"):
            data = os.pread(handle, length, offset)
        else:  # pragma: no cover (Windows)
            with self._lock:
                os.lseek(handle, offset, os.SEEK_SET)
                data = os.read(handle, length)
        if len(data) != length:
            raise ValueError(f"{self.files[file]} is shorter than when it was indexed")
        return data
