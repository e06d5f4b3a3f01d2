"""The MCAP file format at the record level: opcodes, the summary section, chunks and their compression.

An MCAP file is the magic bytes, then records of (opcode uint8, length uint64, body), then a footer and
the magic again (https://mcap.dev/spec). Only what the index pass and the message fetcher need is parsed
here; record bodies (schemas, channels, metadata) are decoded with the ``mcap`` package, imported only
when a recording is read.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from recon.errors import InputError

MAGIC = b"\x89MCAP0\r\n"

HEADER, FOOTER, SCHEMA, CHANNEL, MESSAGE, CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
CHUNK_INDEX, METADATA, METADATA_INDEX = 0x08, 0x0C, 0x0D
RECORD = struct.Struct("<BQ")  # opcode, length
_FOOTER_SIZE = 9 + 20


@dataclass
class Summary:
    """What a file's summary section lists: schema, channel and chunk index records, metadata offsets."""

    schemas: list[Any]
    channels: list[Any]
    chunks: list[Any]
    metadata_offsets: list[int]


def read_summary(stream: Any, size: int, path: Path) -> Summary | None:
    """Schemas, channels and chunk indexes from the summary section; None without a usable one."""
    if size < 8 + _FOOTER_SIZE + 8:
        return None
    stream.seek(size - 8)
    if stream.read(8) != MAGIC:
        return None
    stream.seek(size - 8 - _FOOTER_SIZE)
    footer = stream.read(_FOOTER_SIZE)
    opcode, length = RECORD.unpack_from(footer)
    if opcode != FOOTER or length != 20:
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


def _parse_summary(data: bytes, path: Path, position: int) -> Summary:
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, ChunkIndex, MetadataIndex, Schema

    summary = Summary([], [], [], [])
    readers = {SCHEMA: Schema.read, CHANNEL: Channel.read, CHUNK_INDEX: ChunkIndex.read}
    for opcode, offset, length in walk_records(data, path, position):
        if opcode in readers or opcode == METADATA_INDEX:
            stream = ReadDataStream(io.BytesIO(data[offset : offset + length]))
            try:
                record = MetadataIndex.read(stream) if opcode == METADATA_INDEX else readers[opcode](stream)
            except Exception as exc:
                raise InputError(path, f"corrupt summary record ({exc})") from None
            if opcode == SCHEMA:
                summary.schemas.append(record)
            elif opcode == CHANNEL:
                summary.channels.append(record)
            elif opcode == CHUNK_INDEX:
                summary.chunks.append(record)
            else:
                summary.metadata_offsets.append(record.offset)
    return summary


def walk_records(data: bytes, path: Path, position: int) -> Iterator[tuple[int, int, int]]:
    """(opcode, body offset, body length) of each record in ``data`` (chunk records or a summary section)."""
    offset, size = 0, len(data)
    while offset < size:
        if offset + 9 > size:
            raise InputError(path, f"corrupt MCAP: a record inside the block at byte {position} is cut off")
        opcode, length = RECORD.unpack_from(data, offset)
        if offset + 9 + length > size:
            raise InputError(path, f"corrupt MCAP: a record inside the block at byte {position} runs past its end")
        yield opcode, offset + 9, length
        offset += 9 + length


def read_record_at(stream: Any, offset: int, path: Path, expected: int) -> bytes:
    """The body of the record whose opcode is at byte ``offset``; InputError unless it has opcode ``expected``."""
    stream.seek(offset)
    head = stream.read(9)
    if len(head) < 9 or RECORD.unpack(head)[0] != expected:
        raise InputError(path, f"corrupt MCAP: the summary points at byte {offset}, which holds no such record")
    body = stream.read(RECORD.unpack(head)[1])
    if len(body) < RECORD.unpack(head)[1]:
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
