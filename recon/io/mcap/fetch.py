"""Random access to the messages of an indexed MCAP recording: seek to a chunk, decompress, slice."""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from typing import Any

from recon.io.mcap.records import CHUNK, RECORD, decompress, parse_chunk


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
        opcode, length = RECORD.unpack(self._read(file, position, 9))
        if opcode != CHUNK:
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
